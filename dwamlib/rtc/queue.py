"""The rolling action queue at the control rate and the latency tracker (the paper's Section 3.4;
`docs/rtc.md`).

Timeline. A chunk sampled from the observation of control step ``k`` holds the actions meant for
steps ``k, k + 1, ...``. While it is computed the robot keeps executing the current plan, so when
it arrives at step ``m`` its first ``m - k`` actions are already in the past: ``push`` drops
exactly those and the rest replaces the plan from step ``m`` on. A tick that finds no action for its
step is an idle tick (the robot holds its position). With an inference latency ``L`` and a control
period ``dt`` the chunk is first used at step ``k + floor(L / dt) + 1``: that count is the inference
delay ``d`` that RTC freezes.
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np

from dwamlib.rtc.guidance import blend_chunks


def delay_steps(latency: float, dt: float) -> int:
    """Control steps executed while one inference of ``latency`` seconds runs: floor(L / dt) + 1."""
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    return int(math.floor(latency / dt + 1e-9)) + 1


class LatencyTracker:
    """Recent inference latencies (s) -> a conservative estimate and the delay in control steps."""

    def __init__(self, window: int = 10, initial: float | None = None):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._lat: deque[float] = deque(maxlen=window)
        self.initial = initial
        self.count = 0

    def record(self, seconds: float) -> None:
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"a latency must be finite and >= 0, got {seconds!r}")
        self._lat.append(float(seconds))
        self.count += 1

    # a latency more than this many times the median of the others is one spike, not the
    # machine's pace: it is left out of the estimate (it would freeze ``window`` prefixes)
    SPIKE = 3.0

    def estimate(self) -> float | None:
        """The largest of the recent latencies, but for one spike: with 3 or more, the largest
        is left out where it exceeds ``SPIKE`` times the median of the others (None before the
        first one without ``initial``)."""
        if not self._lat:
            return self.initial
        lat = sorted(self._lat)
        if len(lat) >= 3 and lat[-1] > self.SPIKE * float(np.median(lat[:-1])):
            return lat[-2]
        return lat[-1]

    def delay_steps(self, dt: float, latency: float | None = None) -> int:
        """Control steps executed while one inference runs (``delay_steps``); 1 before any."""
        lat = self.estimate() if latency is None else latency
        if lat is None:
            if dt <= 0:
                raise ValueError(f"dt must be > 0, got {dt}")
            return 1
        return delay_steps(lat, dt)


class ActionQueue:
    """The plan of future actions, indexed by absolute control step. Thread-safe."""

    def __init__(self):
        self.step = 0  # the control step of the next pop
        self._start = 0  # the control step of self._plan[0]
        self._plan = np.zeros((0, 0))
        self.idle_ticks = 0
        self.dropped = 0
        self.chunks = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return self._remaining_count()

    def _remaining_count(self) -> int:
        return max(0, self._start + len(self._plan) - self.step)

    def remaining(self) -> np.ndarray:
        """The planned actions for steps step, step + 1, ... (n, A)."""
        with self._lock:
            return (
                self._plan[self.step - self._start :].copy()
                if self._remaining_count()
                else (np.zeros((0,) + self._plan.shape[1:]))
            )

    def needs_query(self, request_at: int) -> bool:
        """At most ``request_at`` actions remain (``RTCConfig.request_at``: H - s)."""
        return len(self) <= request_at

    def push(
        self,
        chunk: np.ndarray,
        obs_step: int,
        blend: tuple[int, float] | None = None,
    ) -> int:
        """Replace the plan with ``chunk`` (H, A), sampled from the observation of ``obs_step``.

        Drops the actions for steps already executed and returns how many. ``blend`` =
        (overlap, max_weight) merges the old plan's actions into the head of the new one (the
        paper's chunk blend) instead of switching hard.
        """
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or len(chunk) == 0:
            raise ValueError(f"a chunk must be (H, A) with H >= 1, got shape {chunk.shape}")
        with self._lock:
            if obs_step > self.step:
                raise ValueError(
                    f"a chunk from the observation of step {obs_step} cannot arrive before "
                    f"step {obs_step} (now {self.step})"
                )
            drop = self.step - obs_step
            fresh = chunk[drop:]
            if blend is not None and self._remaining_count() and len(fresh):
                old = self._plan[self.step - self._start :]
                fresh = blend_chunks(old, fresh, *blend)
            self._plan, self._start = fresh, self.step
            self.dropped += min(drop, len(chunk))
            self.chunks += 1
            return min(drop, len(chunk))

    def pop(self) -> np.ndarray | None:
        """The action of the current step (None: an idle tick); advances the step."""
        with self._lock:
            a = None
            if self._remaining_count():
                a = self._plan[self.step - self._start].copy()
            else:
                self.idle_ticks += 1
            self.step += 1
            return a
