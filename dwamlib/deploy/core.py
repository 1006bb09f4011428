"""Execution of action chunks at the control rate: synchronous, RealCore, RealCore + RTC.

``ChunkExecutor`` holds the policy-facing logic shared by both runners: when to query, what the
query gets for real-time chunking, how a result enters the ``ActionQueue``.

- ``sync``: query when the queue is empty and execute the whole chunk from its first action; the
  robot holds while the policy thinks (the paper's "standard synchronous" row: the
  perception-execution gap equals the latency).
- ``realcore``: query when fewer than ``prefetch`` (4) actions remain, keep executing meanwhile,
  splice the result by dropping the actions executed during inference (no guidance).
- ``rtc``: RealCore + real-time chunking (``RTCConfig.method``: guided inpainting by default).

``RealCore`` runs the loop on the wall clock with inference in its own thread, a watchdog and a
safety layer; ``simulate_execution`` runs the same logic on a simulator's clock with a measured or
injected latency (deterministic, for evaluation).
"""

from __future__ import annotations

import math
import queue as queue_mod
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dwamlib.deploy.robot import Robot, SafetyLayer
from dwamlib.rtc import ActionQueue, LatencyTracker, RTCConfig
from dwamlib.sim.env import CONTROL_DT

EXECUTIONS = ("sync", "realcore", "rtc")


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
    late_ticks: int = 0
    timeouts: int = 0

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
    def __init__(
        self,
        execution: str = "rtc",
        rtc: RTCConfig | None = None,
        dt: float = CONTROL_DT,
        latency_margin: float = 1.0,
    ):
        if execution not in EXECUTIONS:
            raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
        if latency_margin < 1.0:
            raise ValueError(f"latency_margin must be >= 1, got {latency_margin}")
        self.execution, self.rtc, self.dt = execution, rtc or RTCConfig(), dt
        self.latency_margin = latency_margin
        self.queue = ActionQueue(prefetch=self.rtc.prefetch)
        self.latency = LatencyTracker()
        self.obs_steps: list[int] = []  # per delivered chunk (its id): its observation's step
        self._where: dict[int, tuple[int, int]] = {}  # step -> (chunk id, index)

    def wants_query(self) -> bool:
        if self.execution == "sync":
            return len(self.queue) == 0
        return self.queue.needs_query(self.prefetch())

    def prefetch(self) -> int:
        """Query when fewer actions than this remain: the paper's 4, or d + 1 if the delay d of
        the largest recent latency (times ``latency_margin``, for a measured, jittery latency)
        needs more (``RTCConfig.adaptive_prefetch``)."""
        p = self.rtc.prefetch
        est = self.latency.estimate()
        if self.rtc.adaptive_prefetch and est is not None:
            p = max(p, self.latency.delay_steps(self.dt, est * self.latency_margin) + 1)
        return min(p, self.rtc.horizon)

    def query_kwargs(self) -> dict:
        """Keyword arguments of ``Policy.query`` for a query from the current step's
        observation (before this step's action is popped)."""
        if self.execution != "rtc" or self.rtc.method in ("naive", "blend"):
            return {}
        return dict(
            prev_actions=self.queue.remaining(),
            inference_delay=self.latency.delay_steps(self.dt),
            rtc=self.rtc,
        )

    def ready_step(self, obs_step: int, latency: float) -> int:
        """The first step at which a chunk computed in ``latency`` seconds can be used."""
        if self.execution == "sync":  # the loop waits: usable as soon as it is there
            return obs_step + math.ceil(latency / self.dt - 1e-9)
        return obs_step + self.latency.delay_steps(self.dt, latency)

    def deliver(self, chunk: np.ndarray, obs_step: int, latency: float | None = None) -> int:
        """Enter a finished chunk; returns its id."""
        if latency is not None:
            self.latency.record(latency)
        cid = len(self.obs_steps)
        now = self.queue.step
        if self.execution == "sync":
            self.queue.push(chunk, now)
            shift = 0
        else:
            blend = None
            if self.execution == "rtc" and self.rtc.method == "blend":
                blend = (self.rtc.blend_overlap, self.rtc.blend_max_weight)
            self.queue.push(chunk, obs_step, blend=blend)
            shift = now - obs_step
        self.obs_steps.append(obs_step)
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
        "late_ticks": trace.late_ticks,
        "timeouts": trace.timeouts,
    }


# --------------------------------------------------------------------------------------------
# simulated clock
# --------------------------------------------------------------------------------------------


def simulate_execution(
    policy,
    env,
    *,
    execution: str = "rtc",
    rtc: RTCConfig | None = None,
    latency: float | None = None,
    seed: int | None = None,
    max_seconds: float | None = None,
    generator=None,
    on_tick: Callable | None = None,
) -> tuple[dict, Trace]:
    """One episode with the world advancing on the simulator's clock while the policy thinks.

    ``latency`` (s) is injected for every query; None uses each query's measured wall time.
    Under ``env.clock == "sync"`` the world does not move while the robot holds, so with
    ``execution="sync"`` and ``latency=0`` this is DOMINO's synchronous protocol.
    Returns (outcome and metrics, trace).
    """
    ex = ChunkExecutor(execution, rtc, CONTROL_DT)
    trace = Trace(CONTROL_DT)
    safety = SafetyLayer()
    obs = env.reset(seed)
    history = policy.new_history()
    q_cmd, info = np.asarray(obs.state[:7], np.float64), None
    pending, k = None, 0
    limit = max_seconds if max_seconds is not None else float("inf")
    while not env.done and k * CONTROL_DT < limit:
        image = env.render(policy.camera)
        history.push(image, k * CONTROL_DT)
        if pending is None and ex.wants_query():
            t0 = time.perf_counter()
            chunk = policy(
                {policy.camera: image},
                env.state(),
                history,
                obs.instruction,
                generator=generator,
                **ex.query_kwargs(),
            )
            lat = time.perf_counter() - t0 if latency is None else float(latency)
            pending = (chunk, k, ex.ready_step(k, lat), lat)
        if pending is not None and pending[2] <= k:
            chunk, s, _, lat = pending
            cid = ex.deliver(chunk, s, lat)
            trace.chunks.append(dict(id=cid, obs_step=s, arrival=k, latency=lat, chunk=chunk))
            pending = None
        a, cid, idx = ex.pop()
        safe = None if a is None else safety.filter(a, q_cmd)
        if safe is None:
            info = env.advance(CONTROL_DT) or info  # frozen under the sync clock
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
    )
    return out, trace


# --------------------------------------------------------------------------------------------
# wall clock
# --------------------------------------------------------------------------------------------


class InferenceError(RuntimeError):
    pass


class RealCore:
    """The real-time runtime: a control loop on the wall clock, inference beside it.

    Every tick (``hz``, 20 by default): collect a finished chunk, read the robot, push the head
    frame into the streaming ``MotionHistory``, request a chunk when the executor wants one, then
    send the queue's action through the safety layer. The watchdog holds position whenever no
    valid action is available (queue empty, inference stalled, action refused); an inference
    running longer than ``timeout`` s is counted and, past ``abort_after`` s, stops the run.

    Threads: the control loop runs in its own thread ("dwamlib-control") and inference in the
    calling (main) thread, on the newest frame. PyTorch on the CPU ran the tiny model 2-3x slower
    from a secondary thread than from the main one on the project's machines, and the control
    loop needs no PyTorch. A failure of inference, an exception in the loop or Ctrl-C stops both
    and holds the robot (closing it is the caller's: ``Robot.close``); errors are raised again,
    Ctrl-C ends the run with ``interrupted`` in its summary.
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
        safety: SafetyLayer | None = None,
        on_tick: Callable | None = None,
        generator=None,
        warmup: bool = True,
    ):
        if hz <= 0 or timeout <= 0 or abort_after < timeout:
            raise ValueError(f"need hz > 0 and 0 < timeout <= abort_after, got {hz, timeout}")
        self.policy, self.robot, self.instruction = policy, robot, instruction
        self.dt = 1.0 / hz
        # the wall-clock latency jitters (and grows when the control loop runs beside it): ask
        # for the next chunk with twice the largest recent latency to spare
        self.ex = ChunkExecutor(execution, rtc, self.dt, latency_margin=2.0)
        self.timeout, self.abort_after = timeout, abort_after
        self.safety = safety or SafetyLayer(dt=self.dt)
        self.on_tick, self.generator, self.warmup = on_tick, generator, warmup
        self.history = policy.new_history()
        self._lock = threading.Lock()
        self._requests: queue_mod.Queue = queue_mod.Queue()
        self._results: queue_mod.Queue = queue_mod.Queue()
        self._stop = threading.Event()
        self._latest = None
        self._error: BaseException | None = None
        self._interrupted = False
        self.trace = Trace(self.dt)
        self.last_chunk: np.ndarray | None = None
        self.last_flow: np.ndarray | None = None

    def warm_up(self) -> float:
        """Untimed queries on the current observation (loads the text encoder, allocates the
        kernels' buffers, runs the guided path's first backward pass) so that the first timed
        query is a normal one; returns the seconds spent."""
        t0 = time.perf_counter()
        hist = self.policy.new_history()
        images = self.robot.read_images()
        hist.push(images[self.policy.camera], 0.0)
        state, motion = self.robot.read_state(), hist.observation()
        chunk = self.policy.query(images, state, motion, self.instruction)
        if self.ex.execution == "rtc":
            kw = dict(prev_actions=chunk[:4], inference_delay=2, rtc=self.ex.rtc)
            self.policy.query(images, state, motion, self.instruction, **kw)
            t1 = time.perf_counter()  # a steady guided query: the tracker's first measurement
            self.policy.query(images, state, motion, self.instruction, **kw)
            self.ex.latency.record(time.perf_counter() - t1)
        return time.perf_counter() - t0

    # inference (the calling thread) ----------------------------------------------------------
    def _infer(self, req: dict) -> None:
        try:
            t0 = time.perf_counter()
            with self._lock:  # the newest frame and its motion history
                images, state, step = self._latest
                motion = self.history.observation()
            kw = dict(req)
            first = kw.pop("_step")
            if "prev_actions" in kw:  # align with the newest frame
                kw["prev_actions"] = kw["prev_actions"][step - first :]
            chunk = self.policy.query(
                images, state, motion, self.instruction, generator=self.generator, **kw
            )
            self._results.put((chunk, step, time.perf_counter() - t0, motion.flow_rgb))
        except Exception as e:  # reported to the control loop
            self._results.put(e)

    def run(self, seconds: float) -> dict:
        """Run for ``seconds`` (or until the robot reports ``done``); returns the summary
        (``execution_metrics`` + safety counts + the robot's outcome where it has one)."""
        if self.warmup:
            self.warm_up()
        control = threading.Thread(
            target=self._control, args=(seconds,), name="dwamlib-control", daemon=True
        )
        # the tiny model runs thousands of short PyTorch calls between which the inference
        # thread holds the GIL; a short switch interval lets the control loop in on time
        switch = sys.getswitchinterval()
        sys.setswitchinterval(2e-4)
        control.start()
        try:
            while control.is_alive():
                try:
                    req = self._requests.get(timeout=0.02)
                except queue_mod.Empty:
                    continue
                self._infer(req)
        except KeyboardInterrupt:
            self._interrupted = True
        finally:
            self._stop.set()
            control.join()
            sys.setswitchinterval(switch)
        if self._error is not None:
            raise self._error
        out = execution_metrics(self.trace)
        out.update(
            interrupted=self._interrupted,
            clipped_position=self.safety.clipped_position,
            clipped_velocity=self.safety.clipped_velocity,
            refused=self.safety.refused,
        )
        if hasattr(self.robot, "outcome"):
            out.update(self.robot.outcome())
        return out

    # the control loop (its own thread) -------------------------------------------------------
    def _control(self, seconds: float) -> None:
        try:
            self._loop(seconds)
        except KeyboardInterrupt:
            self._interrupted = True
        except BaseException as e:
            self._error = e
        finally:
            try:
                self.robot.hold()
                self.robot.end_thread()
            except Exception as e:
                self._error = self._error or e

    def _loop(self, seconds: float) -> None:
        robot, ex, tr = self.robot, self.ex, self.trace
        q_cmd = np.asarray(robot.read_state()[:7], np.float64)
        in_flight_since, timed_out, k = None, False, 0
        t_start = robot.now()
        while k * self.dt < seconds and not robot.done and not self._stop.is_set():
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
            while not self._results.empty():
                res = self._results.get()
                if isinstance(res, BaseException):
                    raise InferenceError(f"inference failed: {res!r}") from res
                chunk, s, lat, flow = res
                cid = ex.deliver(chunk, s, lat)
                tr.chunks.append(dict(id=cid, obs_step=s, arrival=k, latency=lat))
                self.last_chunk, self.last_flow = chunk, flow
                in_flight_since = None
            images, state = robot.read_images(), robot.read_state()
            with self._lock:
                self.history.push(images[self.policy.camera], k * self.dt)
                self._latest = (images, state, k)
            if in_flight_since is None and ex.wants_query():
                self._requests.put({**ex.query_kwargs(), "_step": k})
                in_flight_since, timed_out = now, False
            elif in_flight_since is not None:
                stalled = now - in_flight_since
                if stalled > self.timeout and not timed_out:
                    tr.timeouts, timed_out = tr.timeouts + 1, True
                if stalled > self.abort_after:
                    raise InferenceError(f"no chunk for {stalled:.1f} s: inference stalled")
            a, cid, idx = ex.pop()
            safe = None if a is None else self.safety.filter(a, q_cmd)
            if safe is None:  # the watchdog: hold position
                robot.hold()
            else:
                q_cmd = safe[0]
                robot.command(q_cmd, safe[1])
            _record(tr, ex, k, now - t_start, a, q_cmd, cid, idx, in_flight_since is not None)
            if self.on_tick is not None:
                self.on_tick(k, self)
            k += 1
