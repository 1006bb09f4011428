"""The execution logic on the wall clock (``RealCore``): the policy in its own process
(``InferenceProcess``), a watchdog that holds the robot on every period a command is missing,
and the safety layer between every command and the robot."""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from dwamlib.deploy.executor import (
    ChunkExecutor,
    Trace,
    deliver,
    execution_metrics,
    hold_ticks,
    record,
)
from dwamlib.deploy.inference import InferenceError, InferenceProcess
from dwamlib.deploy.robot import Robot, SafetyLayer
from dwamlib.model.inputs import check_cameras
from dwamlib.rtc import (
    RTCConfig,
    check_execution,
    make_prefix,
)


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
                deliver(ex, tr, chunk, s, k, rtt, kind, compute=compute)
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
            record(tr, ex, k, now - t_start, a, shown, cid, idx, in_flight is not None)
            if self.on_tick is not None:
                self.on_tick(k, ex, tr)
            k += 1
