"""The execution logic shared by every runner, and what it is measured by.

``ChunkExecutor`` holds the policy-facing logic: when to query, what the query gets for
real-time chunking (``dwamlib.rtc.make_prefix``), how a result enters the ``ActionQueue``
(non-finite and stale chunks are refused there, so a bad chunk never becomes a guidance target).
The execution modes are ``dwamlib.rtc.EXECUTIONS``: ``sync`` (query when the queue is empty,
execute the whole chunk; the robot holds meanwhile), ``realcore`` (request at H - s left,
splice), ``blend`` / ``rtc_hard`` (baselines), ``rtc``, ``rtc_sg`` and ``rtc_paper`` (guided
inpainting with the reference's, the stop-gradient and the paper's settings). A ``Trace``
records every tick; ``execution_metrics`` turns it into the execution ablation's numbers;
``measure_guided_cost`` times a guided query against an unguided one. The runners:
``dwamlib.deploy.simulated`` (the simulator's clock) and ``dwamlib.deploy.realtime`` (the wall
clock).
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass, field

import numpy as np

from dwamlib.fr3 import ACTION_DIM, CONTROL_DT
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


def record(trace, ex, step, t, a, q, cid, idx, in_flight) -> None:
    """Append tick ``step`` (at time ``t`` s) to ``trace``: the action ``a`` executed (None: the
    robot held), the joint command ``q``, the chunk ``cid`` and index ``idx`` it came from
    (``ChunkExecutor.pop``), the queue's length and whether a query was in flight."""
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


def probe_observation(policy):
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
    images, state, motion = probe_observation(policy)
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


def deliver(ex, trace, chunk, obs_step, arrival, latency, kind, **extra) -> int | None:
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
