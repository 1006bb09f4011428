"""Execution of action chunks at the control rate, on the simulator's clock or the wall clock.

``ChunkExecutor`` holds the policy-facing logic shared by both runners: when to query, what the
query gets for real-time chunking (``dwamlib.rtc.make_prefix``), how a result enters the
``ActionQueue`` (non-finite and stale chunks are refused there, so a bad chunk never becomes a
guidance target). The execution modes are ``dwamlib.rtc.EXECUTIONS``: ``sync`` (query when the
queue is empty, execute the whole chunk; the robot holds meanwhile), ``realcore`` (request at
H - s left, splice), ``blend`` / ``rtc_hard`` (baselines), ``rtc`` and ``rtc_paper`` (guided
inpainting with the reference and the paper's settings).

``simulate_execution`` runs the logic on a simulator's clock with a measured or injected latency
(deterministic, for evaluation); a guided query's injected latency is scaled by its measured cost
relative to an unguided one. ``RealCore`` runs it on the wall clock with the policy in its own
process, a watchdog and a safety layer.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from dwamlib.deploy.inference import InferenceError, InferenceProcess
from dwamlib.deploy.robot import Robot, SafetyLayer
from dwamlib.fr3 import ACTION_DIM, CONTROL_DT
from dwamlib.model.inputs import check_cameras
from dwamlib.rtc import (
    JOINS,
    ActionQueue,
    LatencyTracker,
    RTCConfig,
    check_execution,
    delay_steps,
    make_prefix,
)

KINDS = ("plain", "guided")  # an unguided query and a guided (vector-Jacobian product) one


@dataclass
class Trace:
    """One record per control tick (see ``execution_metrics``)."""

    dt: float
    steps: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    executed: list[bool] = field(default_factory=list)  # False: idle tick (held)
    q: list[np.ndarray] = field(default_factory=list)  # the joint command in force
    chunk: list[int] = field(default_factory=list)  # id of the chunk the action came from, -1
    offset: list[int] = field(default_factory=list)  # ticks between intended and actual time
    queue_len: list[int] = field(default_factory=list)
    in_flight: list[bool] = field(default_factory=list)
    chunks: list[dict] = field(default_factory=list)  # id, obs_step, arrival, latency, chunk
    flow: np.ndarray | None = None  # the history flow (K, h, w, 3) of the newest query
    late_ticks: int = 0
    timeouts: int = 0
    refused_chunks: int = 0  # non-finite chunks, never entered into the queue
    stale_chunks: int = 0  # chunks that arrived later than the executor's max_age

    def to_dict(self) -> dict:
        return {
            "dt": self.dt,
            "steps": self.steps,
            "executed": self.executed,
            "chunk": self.chunk,
            "queue_len": self.queue_len,
            "q": np.asarray(self.q).tolist(),
            "chunks": [
                {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
                for c in self.chunks
            ],
        }


class ChunkExecutor:
    """When to query, what the query gets, how its chunk joins the plan (module docstring).

    ``expected`` seeds the latency trackers per query kind (``plain`` / ``guided``, seconds):
    the injected latencies under the simulated clock, the warm-up's measurements in RealCore.
    Until a kind has a latency the delay is ``rtc.inference_delay``. ``latency_margin`` scales the
    latency when deciding how early to request (a jittery wall clock); ``max_age`` (s) discards
    chunks that arrive later than that after their observation.
    """

    def __init__(
        self,
        execution: str = "rtc",
        rtc: RTCConfig | None = None,
        dt: float = CONTROL_DT,
        latency_margin: float = 1.0,
        expected: dict[str, float] | None = None,
        max_age: float | None = None,
    ):
        check_execution(execution)
        if latency_margin < 1.0:
            raise ValueError(f"latency_margin must be >= 1, got {latency_margin}")
        self.execution, self.join = execution, JOINS[execution]
        self.rtc = rtc or RTCConfig.for_execution(execution)
        self.dt, self.latency_margin, self.max_age = dt, latency_margin, max_age
        expected = expected or {}
        unknown = set(expected) - set(KINDS)
        if unknown:
            raise ValueError(f"expected latencies are per kind {KINDS}, got {sorted(unknown)}")
        self.latency = {k: LatencyTracker(initial=expected.get(k)) for k in KINDS}
        self.queue = ActionQueue()
        self.obs_steps: list[int] = []  # per delivered chunk (its id): its observation's step
        self.switch_gaps: dict[int, float] = {}  # chunk id -> |first executed - old plan| (rad)
        self.modes: list[str] = []  # per delivered chunk: how it joined (``mode``)
        self.refused = self.stale = 0
        self._where: dict[int, tuple[int, int]] = {}  # step -> (chunk id, index)
        self._query_modes: dict[int, str] = {}  # observation step -> mode of its query

    # what the next query is ------------------------------------------------------------------
    def mode(self) -> str:
        """How the next query joins the plan: ``sync`` (requested on an empty queue, its whole
        chunk executed from the step it arrives) or the execution's join (``JOINS``: ``switch``,
        ``blend``, ``hard``, ``guided``). With ``rtc.fallback`` a join whose expected delay does
        not fit (``RTCConfig.fits``) degrades to ``sync``: the delay of the join's own kind of
        query (guided for a guided join, even on an empty queue, where the query has nothing to
        guide), so the regime holds from the first query on."""
        if self.execution == "sync" or not self.rtc.fallback:
            return self.own_mode
        own = "guided" if self.join == "guided" else "plain"
        return self.join if self.rtc.fits(self.delay(own, self.latency_margin)) else "sync"

    @property
    def own_mode(self) -> str:
        """The execution's own mode, ``mode`` without a fallback."""
        return "sync" if self.execution == "sync" else self.join

    def next_kind(self) -> str:
        """``guided`` when the next query will be guided (an old plan exists), else ``plain``."""
        return "guided" if self.mode() == "guided" and len(self.queue) else "plain"

    def expected_latency(self, kind: str | None = None) -> float | None:
        """The latency (s) a query of ``kind`` (default: the next one) is expected to take."""
        kind = kind or self.next_kind()
        lat = self.latency[kind].estimate()
        if lat is None and kind == "guided":  # no guided query measured yet: at least this
            lat = self.latency["plain"].estimate()
        return lat

    def delay(self, kind: str | None = None, margin: float = 1.0) -> int:
        """Control steps the next query is expected to take (floor(L / dt) + 1)."""
        lat = self.expected_latency(kind)
        if lat is None:
            return self.rtc.inference_delay
        return delay_steps(lat * margin, self.dt)

    def request_at(self) -> int:
        """Request the next chunk when at most this many actions are left (``RTCConfig``)."""
        return self.rtc.request_at(self.delay(margin=self.latency_margin))

    def wants_query(self) -> bool:
        if self.mode() == "sync":
            return len(self.queue) == 0
        return self.queue.needs_query(self.request_at())

    def query_kwargs(self) -> dict:
        """Keyword arguments of ``Policy.query`` for a query from the current step's
        observation (before this step's action is popped): the RTC prefix where there is one.
        Fixes the query's mode (``mode``), which its ``ready_step`` and ``deliver`` follow."""
        mode = self._query_modes[self.queue.step] = self.mode()
        if mode not in ("guided", "hard"):
            return {}
        prefix = make_prefix(self.queue.remaining(), self.delay(), self.rtc, mode)
        return {} if prefix is None else {"prefix": prefix}

    def _mode_of(self, obs_step: int) -> str:
        """The mode fixed for the query from ``obs_step`` (the execution's own without one)."""
        return self._query_modes.get(obs_step, self.own_mode)

    def ready_step(self, obs_step: int, latency: float) -> int:
        """The first step at which a chunk computed in ``latency`` seconds can be used."""
        if self._mode_of(obs_step) == "sync":  # the loop waits: usable as soon as it is there
            return obs_step + math.ceil(latency / self.dt - 1e-9)
        return obs_step + delay_steps(latency, self.dt)

    # results -----------------------------------------------------------------------------------
    def deliver(
        self, chunk: np.ndarray, obs_step: int, latency: float | None = None, kind: str = "plain"
    ) -> int | None:
        """Enter a finished chunk; returns its id, or None when it is refused (not (H, 8) or
        non-finite: it must never become the next query's guidance target) or stale (older
        than ``max_age``)."""
        mode = self._mode_of(obs_step)
        self._query_modes.pop(obs_step, None)
        if latency is not None:
            self.latency[kind].record(latency)
        chunk = np.asarray(chunk, dtype=np.float64)
        shape = (self.rtc.horizon, ACTION_DIM)
        if chunk.shape != shape or not np.isfinite(chunk).all():  # never the next query's guide
            self.refused += 1
            return None
        now = self.queue.step
        if self.max_age is not None and (now - obs_step) * self.dt > self.max_age:
            self.stale += 1
            return None
        old = self.queue.remaining()
        cid = len(self.obs_steps)
        if mode == "sync":
            self.queue.push(chunk, now)
            shift = 0
        else:
            blend = None
            if mode == "blend":
                blend = (self.rtc.blend_overlap, self.rtc.blend_max_weight)
            self.queue.push(chunk, obs_step, blend=blend)
            shift = now - obs_step
        new = self.queue.remaining()
        if len(old) and len(new):  # the switch: what runs now against what the old plan had
            self.switch_gaps[cid] = float(np.linalg.norm(new[0, :7] - old[0, :7]))
        self.obs_steps.append(obs_step)
        self.modes.append(mode)
        for i in range(len(chunk) - shift):
            self._where[now + i] = (cid, i + shift)
        return cid

    def pop(self) -> tuple[np.ndarray | None, int, int]:
        """(action or None, chunk id or -1, index in the chunk or -1) of the current step."""
        step = self.queue.step
        a = self.queue.pop()
        if a is None:
            return None, -1, -1
        cid, idx = self._where.pop(step)
        return a, cid, idx


def _record(trace, ex, step, t, a, q, cid, idx, in_flight):
    trace.steps.append(step)
    trace.times.append(t)
    trace.executed.append(a is not None)
    trace.q.append(np.array(q, dtype=np.float64))
    trace.chunk.append(cid)
    trace.offset.append(step - ex.obs_steps[cid] - idx if cid >= 0 else 0)
    trace.queue_len.append(len(ex.queue))
    trace.in_flight.append(in_flight)


def execution_metrics(trace: Trace) -> dict:
    """Idle ticks, the perception-execution gap, the timing offset and chunk-boundary jerk.

    - ``gap_ms``: per chunk, the time from its observation to its first executed action.
    - ``timing_offset_ms``: per executed action, how late it ran against the time it was planned
      for (obs time + index dt): the latency for synchronous execution, 0 after splicing.
    - ``boundary_jerk``: the norm of the third difference of the joint command (rad/s^3) at the
      steps where the executed chunk changes; ``jerk`` the same over all steps.
    - ``switch_gap``: per chunk that replaced a plan, the distance (rad, 7 joints) between its
      first executed action and the old plan's action for the same step: what RTC reduces.
    - ``fallback_queries``: chunks whose query degraded from the execution's own join to
      synchronous execution (``RTCConfig.fallback``).
    """
    dt, n = trace.dt, len(trace.steps)
    executed = np.asarray(trace.executed, bool)
    first: dict[int, int] = {}
    for s, c in zip(trace.steps, trace.chunk, strict=True):
        if c >= 0 and c not in first:
            first[c] = s
    obs = {c["id"]: c["obs_step"] for c in trace.chunks}
    gaps = [(first[c] - obs[c]) * dt for c in first]
    offsets = [o * dt for o, e in zip(trace.offset, executed, strict=True) if e]
    q = np.asarray(trace.q) if n else np.zeros((0, 7))
    jerk = np.full(n, np.nan)
    if n >= 4:
        d3 = q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3]
        jerk[3:] = np.linalg.norm(d3, axis=1) / dt**3
    chunk = np.asarray(trace.chunk)
    switch = [
        i for i in range(1, n) if chunk[i] >= 0 and chunk[i] != chunk[i - 1] and chunk[i - 1] >= 0
    ]
    bj = [jerk[i] for i in switch if np.isfinite(jerk[i])]
    lat = [c["latency"] for c in trace.chunks if c.get("latency") is not None]
    sg = [c["switch_gap"] for c in trace.chunks if c.get("switch_gap") is not None]
    return {
        "ticks": n,
        "idle_ticks": int(n - executed.sum()),
        "queries": len(trace.chunks),
        "latency_ms": float(1e3 * np.mean(lat)) if lat else float("nan"),
        "latency_p95_ms": float(1e3 * np.percentile(lat, 95)) if lat else float("nan"),
        "gap_ms": float(1e3 * np.mean(gaps)) if gaps else float("nan"),
        "timing_offset_ms": float(1e3 * np.mean(offsets)) if offsets else float("nan"),
        "boundary_jerk": float(np.mean(bj)) if bj else float("nan"),
        "jerk": float(np.nanmean(jerk)) if n >= 4 else float("nan"),
        "boundaries": len(switch),
        "switch_gap": float(np.mean(sg)) if sg else float("nan"),
        "late_ticks": trace.late_ticks,
        "timeouts": trace.timeouts,
        "refused_chunks": trace.refused_chunks,
        "stale_chunks": trace.stale_chunks,
        "fallback_queries": sum(c.get("fallback", False) for c in trace.chunks),
    }


# --------------------------------------------------------------------------------------------
# simulated clock
# --------------------------------------------------------------------------------------------

_GUIDED_COST: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def hold_ticks(policy, dt: float, seconds: float | None = None) -> int:
    """The control ticks (period ``dt``) ``policy`` first holds its start pose, watching the
    target, before its first query: its ``Policy.hold_start`` (0 for a policy without one), or
    ``seconds`` in its place."""
    if seconds is None:
        seconds = float(getattr(policy, "hold_start", 0.0))
    if not (math.isfinite(seconds) and seconds >= 0):
        raise ValueError(f"hold_start must be a finite time >= 0 s, got {seconds!r}")
    return int(round(seconds / dt))


def sim_observation(policy, frame, env) -> tuple[dict[str, np.ndarray], dict]:
    """What a query of ``policy`` is handed in a simulator ``env``: the frames of its cameras
    (``frame(camera)``: the frame already rendered or a fresh render) and, for a reference policy
    that declares ``needs_privileged``, the simulator's true target state as ``privileged=``."""
    images = {c: frame(c) for c in policy.cameras}
    privileged = getattr(policy, "needs_privileged", False)  # the reference policies' ceiling
    return images, ({"privileged": env.privileged_state()} if privileged else {})


def _probe_observation(policy):
    """A black frame, the home state and a two-frame history: enough to time a query (latency
    does not depend on the values)."""
    h, w = policy.cfg.vae.image_size
    image = np.zeros((h, w, 3), np.uint8)
    hist = policy.new_history()
    for t in range(2):
        hist.push(image, t * CONTROL_DT)
    return (
        {c: image for c in policy.cameras},
        np.asarray(policy.state_norm.mean, np.float64),
        hist.observation(),
    )


def measure_guided_cost(policy, rtc: RTCConfig | None = None, repeats: int = 5) -> float:
    """How much longer a guided query takes than an unguided one on this machine: the median
    over ``repeats`` interleaved pairs (plain, guided) of their latency ratio, after one untimed
    query of each (interleaving cancels the machine's slow drifts in speed). Cached per policy
    object."""
    if not getattr(policy, "guided_sampling", True):  # a regressor: a guided query is a query
        return 1.0
    rtc = rtc or RTCConfig(horizon=policy.cfg.chunk)
    known = _GUIDED_COST.setdefault(policy, {})  # per guidance mode
    if rtc.guidance in known:
        return known[rtc.guidance]
    images, state, motion = _probe_observation(policy)
    instruction = "pick up the object"

    def timed(**kw):
        t0 = time.perf_counter()
        chunk = policy.query(images, state, motion, instruction, **kw)
        return time.perf_counter() - t0, chunk

    _, chunk = timed()
    prefix = make_prefix(chunk[: rtc.request_at()], rtc.inference_delay, rtc, "guided")
    timed(prefix=prefix)
    ratios = []
    for _ in range(max(1, repeats)):
        plain, _ = timed()
        guided, _ = timed(prefix=prefix)
        ratios.append(guided / plain)
    known[rtc.guidance] = ratio = float(np.median(ratios))
    return ratio


def simulate_execution(
    policy,
    env,
    *,
    execution: str = "rtc",
    rtc: RTCConfig | None = None,
    latency: float | None = None,
    guided_cost: float | None = None,
    seed: int | None = None,
    max_seconds: float | None = None,
    generator=None,
    on_tick: Callable | None = None,
    action_noise: float = 0.0,
    hold_start: float | None = None,
    command_filter: bool = False,
) -> tuple[dict, Trace]:
    """One episode with the world advancing on the simulator's clock while the policy thinks.

    ``latency`` (s) is injected for every unguided query; a guided query is injected
    ``latency * guided_cost`` (default: ``measure_guided_cost(policy)`` on this machine), so RTC
    pays for its vector-Jacobian product. None uses each query's measured wall time. The delay d
    of every query is known exactly from the start. Under ``env.clock == "frozen"`` the world does
    not move while the robot holds, so with ``execution="sync"`` and ``latency=0`` this is
    DOMINO's synchronous protocol. ``action_noise`` (rad) adds N(0, action_noise) to every
    executed joint target (seeded by ``seed``): how precise a policy must be. ``hold_start``
    (s; None: the policy's own ``Policy.hold_start``, 0 for policies without one): the robot
    first holds its start pose (gripper open) while the world moves on and the policy's history
    fills, then queries (a policy that watches before it acts). ``command_filter``: the safety
    layer also keeps acceleration and jerk within the FR3's limits, as ``RealCore`` does on a
    real arm (``SafetyLayer.limit_acceleration``). ``on_tick(k, executor, trace)`` is called
    after every tick. Returns (outcome and metrics, trace).
    """
    check_execution(execution)
    if latency is not None and not (math.isfinite(latency) and latency >= 0):
        raise ValueError(f"latency must be a finite number of seconds >= 0, got {latency!r}")
    if guided_cost is not None and not (math.isfinite(guided_cost) and guided_cost > 0):
        raise ValueError(f"guided_cost must be a finite ratio > 0, got {guided_cost!r}")
    rtc = rtc or RTCConfig.for_execution(execution, horizon=policy.cfg.chunk)
    cost = {"plain": 1.0, "guided": 1.0}
    if JOINS[execution] == "guided" and latency:
        measured = guided_cost is None
        cost["guided"] = measure_guided_cost(policy, rtc) if measured else guided_cost
    expected = None if latency is None else {k: latency * c for k, c in cost.items()}
    ex = ChunkExecutor(execution, rtc, CONTROL_DT, expected=expected)
    trace = Trace(CONTROL_DT)
    safety = SafetyLayer(limit_acceleration=command_filter)
    obs = env.reset(seed)
    history = policy.new_history()
    q_cmd, info = np.asarray(obs.state[:7], np.float64), None
    pending, k = None, 0
    limit = max_seconds if max_seconds is not None else float("inf")
    if not (math.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"action_noise must be a finite std >= 0 (rad), got {action_noise!r}")
    noise = np.random.default_rng([0 if seed is None else int(seed), 5])
    hold = hold_ticks(policy, CONTROL_DT, hold_start)
    while not env.done and k * CONTROL_DT < limit:
        image = None if policy.camera is None else env.render(policy.camera)
        history.push(image, k * CONTROL_DT)
        if k < hold:  # watching: the start pose held, the world moves on
            _, cid, idx = ex.pop()  # an idle tick: nothing is planned yet
            _, info = env.step(np.concatenate([q_cmd, [1.0]]))
            _record(trace, ex, k, k * CONTROL_DT, None, q_cmd, cid, idx, False)
            if on_tick is not None:
                on_tick(k, ex, trace)
            k += 1
            continue
        if pending is None and ex.wants_query():
            kind = ex.next_kind()
            t0 = time.perf_counter()
            motion = history.observation()
            trace.flow = getattr(motion, "flow_rgb", None)
            images, extra = sim_observation(
                policy, lambda c, im=image: im if c == policy.camera else env.render(c), env
            )
            chunk = policy.query(
                images,
                env.state(),
                motion,
                obs.instruction,
                generator=generator,
                **ex.query_kwargs(),
                **extra,
            )
            lat = time.perf_counter() - t0 if latency is None else latency * cost[kind]
            pending = (chunk, k, ex.ready_step(k, lat), lat, kind)
        if pending is not None and pending[2] <= k:
            chunk, s, _, lat, kind = pending
            _deliver(ex, trace, chunk, s, k, lat, kind)
            pending = None
        a, cid, idx = ex.pop()
        if a is not None and action_noise:
            a = np.concatenate([a[:7] + noise.normal(0.0, action_noise, 7), a[7:]])
        safe = None if a is None else safety.filter(a, q_cmd)
        if safe is None:
            safety.hold()
            info = env.advance(CONTROL_DT) or info  # nothing moves under the frozen clock
        else:
            q_cmd = safe[0]
            _, info = env.step(np.concatenate([q_cmd, [safe[1]]]))
        _record(trace, ex, k, k * CONTROL_DT, a, q_cmd, cid, idx, pending is not None)
        if on_tick is not None:
            on_tick(k, ex, trace)
        k += 1
    out = execution_metrics(trace)
    out.update(
        success=bool(info.success) if info else False,
        manipulation_score=float(env.manipulation_score()),
        failure_reason=info.failure_reason if info else None,
        clipped_position=safety.clipped_position,
        clipped_velocity=safety.clipped_velocity,
        limited=safety.limited,
        guided_cost=cost["guided"],
    )
    return out, trace


def _deliver(ex, trace, chunk, obs_step, arrival, latency, kind, **extra) -> int | None:
    """Deliver a chunk to the executor and record it (or its refusal) in the trace."""
    cid = ex.deliver(chunk, obs_step, latency, kind)
    trace.refused_chunks, trace.stale_chunks = ex.refused, ex.stale
    if cid is not None:
        trace.chunks.append(
            dict(
                id=cid,
                obs_step=obs_step,
                arrival=arrival,
                latency=latency,
                kind=kind,
                mode=ex.modes[cid],
                fallback=ex.modes[cid] != ex.own_mode,
                switch_gap=ex.switch_gaps.get(cid),
                chunk=np.asarray(chunk),
                **extra,
            )
        )
    return cid


# --------------------------------------------------------------------------------------------
# wall clock
# --------------------------------------------------------------------------------------------


class RealCore:
    """The real-time runtime: a control loop on the wall clock, the policy in its own process.

    Every tick (``hz``, 20 by default): collect the chunks that have arrived (refusing non-finite
    ones and those older than ``stale_after`` s), read the robot, push the head frame into the
    streaming ``MotionHistory``, request a chunk when the executor wants one (the RTC contract:
    at H - s actions left, with the prefix of ``dwamlib.rtc.make_prefix``), then send the queue's
    action through the safety layer. The watchdog commands ``hold()`` every tick on which no
    valid action exists (queue empty, inference stalled, action refused). A query running longer
    than ``timeout`` s is counted; past ``abort_after`` s the run stops with ``InferenceError``
    within one control period, and the inference process is terminated.

    Processes: the loop runs in the calling thread; the policy runs in a child process
    (``InferenceProcess``, ``threads`` PyTorch threads, default all cores but one), so the loop
    never shares the GIL or waits on PyTorch. Before the loop, warm-up queries on the first
    observation load the text encoder, allocate the kernels' buffers and measure an unguided and
    (for guided executions) a guided query: the delay of the first real query is estimated from
    the kind of query it will be. A failure of inference, an exception in the loop or Ctrl-C
    holds the robot and stops the process (closing the robot is the caller's: ``Robot.close``);
    errors are raised again, Ctrl-C ends the run with ``interrupted`` in its summary.
    """

    def __init__(
        self,
        policy,
        robot: Robot,
        instruction: str,
        *,
        execution: str = "rtc",
        rtc: RTCConfig | None = None,
        hz: float = 20.0,
        timeout: float = 1.0,
        abort_after: float = 10.0,
        stale_after: float | None = None,
        safety: SafetyLayer | None = None,
        on_tick: Callable | None = None,
        seed: int | None = None,
        threads: int | None = None,
        warmup: bool = True,
    ):
        if hz <= 0 or timeout <= 0 or abort_after < timeout:
            raise ValueError(f"need hz > 0 and 0 < timeout <= abort_after, got {hz, timeout}")
        check_execution(execution)
        self.policy, self.robot, self.instruction = policy, robot, instruction
        self.dt = 1.0 / hz
        self.execution = execution
        self.rtc = rtc or RTCConfig.for_execution(execution, horizon=policy.cfg.chunk)
        self.timeout, self.abort_after = timeout, abort_after
        self.stale_after = timeout if stale_after is None else stale_after
        # the wall-clock latency jitters: decide how early to request with 1.5x the largest
        # recent latency
        self.ex = ChunkExecutor(
            execution, self.rtc, self.dt, latency_margin=1.5, max_age=self.stale_after
        )
        # a real arm's runtime: acceleration and jerk within the FR3's limits too
        self.safety = safety or SafetyLayer(dt=self.dt, limit_acceleration=True)
        self.on_tick, self.seed, self.threads, self.warmup = on_tick, seed, threads, warmup
        self.history = policy.new_history()
        self.hold_ticks = hold_ticks(policy, self.dt)  # Policy.hold_start
        self._interrupted = False
        self.trace = Trace(self.dt)
        self.warmup_latency: dict[str, float] = {}
        self.inference: InferenceProcess | None = None

    def _observe(self, images, state, motion) -> tuple:
        check_cameras(images, self.policy.cameras)  # any policy object with its cameras
        return {c: images[c] for c in self.policy.cameras}, np.asarray(state), motion

    def warm_up(self, proc: InferenceProcess, timeout: float | None = None) -> dict[str, float]:
        """Untimed then timed queries of each kind the loop will make, on the first observation;
        seeds the executor's latency trackers with the timed round trips (s). The robot is held
        every period meanwhile, and a query unanswered after ``timeout`` (default the loop's
        ``abort_after``) raises ``InferenceError``, as in the loop."""
        timeout = self.abort_after if timeout is None else timeout
        hist = self.policy.new_history()
        images = self.robot.read_images()
        hist.push(images[self.policy.camera], 0.0)
        state = np.asarray(self.robot.read_state(), np.float64)
        if state.shape != (8,) or not np.isfinite(state).all():  # timing needs no true state
            state = np.concatenate([(self.safety.q_min + self.safety.q_max) / 2, [1.0]])
        obs = self._observe(images, state, hist.observation())
        chunk = None
        for kind in ("plain", "guided") if self.ex.join == "guided" else ("plain",):
            kw = {}
            if kind == "guided":
                start = chunk[: self.rtc.request_at()]
                kw = {"prefix": make_prefix(start, self.rtc.inference_delay, self.rtc)}
            for timed in (False, True):
                chunk, rtt = self._wait_holding(
                    proc, proc.submit(*obs, self.instruction, kw), timeout
                )
                if timed:
                    self.warmup_latency[kind] = rtt
                    self.ex.latency[kind].record(rtt)
        return dict(self.warmup_latency)

    def _wait_holding(self, proc: InferenceProcess, rid: int, timeout: float):
        """(chunk, round trip s) of query ``rid``, holding the robot every period until it comes;
        ``InferenceError`` after ``timeout`` s or when the process ends."""
        t0 = time.perf_counter()
        while True:
            for r, chunk, _, rtt in proc.poll():
                if r == rid:
                    return chunk, rtt
            if not proc.alive:
                raise InferenceError(
                    f"the inference process ended (exit code {proc.exitcode}) during the warm-up"
                )
            waited = time.perf_counter() - t0
            if waited > timeout:
                raise InferenceError(
                    f"no chunk for {waited:.1f} s in the warm-up: inference stalled"
                )
            self.robot.hold()
            time.sleep(self.dt)

    def run(self, seconds: float) -> dict:
        """Run for ``seconds`` (or until the robot reports ``done``); returns the summary
        (``execution_metrics`` + safety counts + the robot's outcome where it has one)."""
        proc = self.inference = InferenceProcess(self.policy, threads=self.threads, seed=self.seed)
        error: BaseException | None = None
        # the loop's optical flow (a few ms a tick) on one OpenCV thread: the other cores stay
        # with the inference process (restored afterwards)
        cv_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            proc.start()
            if self.warmup:
                self.warm_up(proc)
            self._loop(seconds, proc)
        except KeyboardInterrupt:
            self._interrupted = True
        except BaseException as e:
            error = e
        finally:
            try:
                self.robot.hold()
                proc.close(tick=self.robot.hold, period=self.dt)  # held every period meanwhile
                self.robot.end_thread()
            except Exception as e:
                error = error or e
                proc.close()
            cv2.setNumThreads(cv_threads)
        if error is not None:
            raise error
        out = execution_metrics(self.trace)
        compute = [c["compute"] for c in self.trace.chunks if c.get("compute") is not None]
        out.update(
            interrupted=self._interrupted,
            compute_ms=float(1e3 * np.mean(compute)) if compute else float("nan"),
            warmup_latency_ms={k: 1e3 * v for k, v in self.warmup_latency.items()},
            inference_threads=proc.threads,
            clipped_position=self.safety.clipped_position,
            clipped_velocity=self.safety.clipped_velocity,
            refused=self.safety.refused,
            refused_state=self.safety.refused_state,
        )
        if hasattr(self.robot, "outcome"):
            out.update(self.robot.outcome())
        return out

    def _loop(self, seconds: float, proc: InferenceProcess) -> None:
        robot, ex, tr = self.robot, self.ex, self.trace
        q_cmd = None  # the last command sent: the first trusted reading until then
        in_flight: tuple | None = None  # (request id, step, kind, start time)
        timed_out, k = False, 0
        t_start = robot.now()
        while k * self.dt < seconds and not robot.done:
            target = t_start + k * self.dt
            wait = target - robot.now()
            if wait > 0:
                time.sleep(wait)
            elif -wait > self.dt:  # missed whole periods: the robot held through them
                missed = int(-wait // self.dt)
                for _ in range(missed):
                    robot.hold()
                    ex.queue.pop()
                tr.late_ticks += missed
                k += missed
                continue
            now = robot.now()
            for rid, chunk, compute, rtt in proc.poll():
                if in_flight is None or rid != in_flight[0]:
                    continue  # an answer nobody waits for any more
                _, s, kind, _ = in_flight
                _deliver(ex, tr, chunk, s, k, rtt, kind, compute=compute)
                in_flight = None
            images, state = robot.read_images(), robot.read_state()
            trusted = self.safety.check_state(state)  # non-finite or out of range: hold
            if trusted and q_cmd is None:
                q_cmd = np.asarray(state[:7], np.float64)
            self.history.push(images[self.policy.camera], k * self.dt)
            # never a query from a reading that cannot be trusted, none while the policy watches
            watching = k < self.hold_ticks
            if trusted and in_flight is None and not watching and ex.wants_query():
                kind = ex.next_kind()
                motion = self.history.observation()
                tr.flow = motion.flow_rgb
                rid = proc.submit(
                    *self._observe(images, state, motion), self.instruction, ex.query_kwargs()
                )
                in_flight, timed_out = (rid, k, kind, now), False
            if in_flight is not None:
                stalled = now - in_flight[3]
                if stalled > self.timeout and not timed_out:
                    tr.timeouts, timed_out = tr.timeouts + 1, True
                if stalled > self.abort_after:
                    robot.hold()
                    raise InferenceError(f"no chunk for {stalled:.1f} s: inference stalled")
                if not proc.alive:
                    robot.hold()
                    raise InferenceError(f"the inference process ended (exit code {proc.exitcode})")
            a, cid, idx = ex.pop()
            safe = None
            if a is not None and trusted and q_cmd is not None:
                safe = self.safety.filter(a, q_cmd)
            if safe is None:  # the watchdog: hold position
                robot.hold()
                self.safety.hold()
                a = None
            else:
                q_cmd = safe[0]
                robot.command(q_cmd, safe[1])
            shown = q_cmd if q_cmd is not None else np.full(7, np.nan)
            _record(tr, ex, k, now - t_start, a, shown, cid, idx, in_flight is not None)
            if self.on_tick is not None:
                self.on_tick(k, ex, tr)
            k += 1
