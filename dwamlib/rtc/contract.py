"""The RTC contract: when a chunk is requested, what its prefix is, how it joins the old one.

The paper's Section 3.4, with Black et al.'s symbols. A chunk holds H actions. While the robot
executes chunk n, chunk n+1 is requested when H - s actions of chunk n are left (s, the *execution
horizon*: how many actions of a chunk run before the next one is asked for). Inference takes d
control steps (the *inference delay*, floor(L / dt) + 1 for a latency L), during which d more of
those H - s actions run. The new chunk is sampled from the observation of the request step, so
its index i is meant for the same step as the old plan's i-th remaining action:

    index i of the new chunk   0 ........ d-1 | d ......... H-s-1 | H-s ........ H-1
    previous plan (prefix y)   executed       | still planned     | nothing planned
    prefix weight w_i          1 (frozen)     | decaying (soft)   | 0 (free)

The soft region (d <= i < H - s) is where RTC does its work: the new chunk's first *executed*
action (index d) is pulled towards what the old plan would have done, so the switch is smooth.
It is non-empty only when H - s > d. With H = 16 and the paper's 173.7 ms at 20 Hz (d = 4), the
default s = 6 requests the next chunk with 10 actions left: 4 frozen, 6 soft, 6 free. It stays
non-empty up to d = 9 (450 ms), which covers a guided query's honest cost (the vector-Jacobian
product makes one about 1.9x an unguided one, so d = 7 at the paper's latency). The paper's own
prefetch (query when fewer than 4 remain) would leave 3 actions for a delay of 4: no overlap to
guide and an idle tick per chunk. When the measured delay no longer fits (d >= H - s) the
request moves earlier (``adaptive``) to d + 1 actions left, so the queue never runs dry while the
latency allows it, and at least one action stays soft.

Beyond the soft region the contract degrades. With d close to H each new chunk contributes one or
two fresh actions after d frozen ones taken from plans that were themselves sampled a delay ago:
the executed plan becomes a chain of stale actions (on the lever log's competent policy RTC falls
from 51 % at 200 ms to 0 % at 400 ms, where a guided query's 667 ms make d = 14 of 16).
``fallback`` degrades instead: a query whose expected delay does not fit (``RTCConfig.fits``:
d < H - s, the contract's own condition for a non-empty soft region) runs synchronously (the robot
holds until its chunk arrives, then executes all of it). Naive switching is no better rung: an
unguided query's smaller delay (no vector-Jacobian product) may still fit at 400 ms (d = 9), but
RealCore there grasps 8 / 240 where synchronous execution grasps 27 / 240 (lever log).

One execution enum names the whole behaviour (``EXECUTIONS``):

- ``sync``: query when the queue is empty and execute all H actions (the robot holds meanwhile);
- ``realcore``: request at H - s left, keep executing, splice by dropping the d executed actions
  (naive switching: the new chunk ignores the old one);
- ``blend``: realcore, then a post-hoc blend of the old plan into the head of the new chunk
  (weight ``blend_max_weight`` 0.5 -> 0 over ``blend_overlap`` = 4 steps; a baseline);
- ``rtc_hard``: realcore with hard prefix masking (a baseline);
- ``rtc``: realcore with guided inpainting, the reference settings (beta = 5, the whole soft
  region guided);
- ``rtc_paper``: guided inpainting as on the paper's robot: the guidance weight capped at
  gamma_max = 0.5 (``max_guidance_weight``) over a 4-step overlap (``overlap``: the soft region is
  cut to the 4 actions after the frozen d);
- ``rtc_fallback``: ``rtc`` with ``fallback``: guided while the guided delay fits, synchronous
  beyond;
- ``rtc_sg``: ``rtc`` with the stop-gradient guidance (``RTCConfig.guidance = "identity"``: the
  correction without the Jacobian, no backward pass, so a guided query costs about an unguided
  one and its delay is smaller).

``make_prefix`` is the one place that aligns the previous plan with the new chunk and computes its
weights; the simulated-clock executor, ``RealCore`` and ``Policy.query`` all go through it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from dwamlib.rtc.guidance import GUIDANCE, SCHEDULES, prefix_weights

EXECUTIONS: dict[str, str] = {
    "sync": "synchronous",
    "realcore": "RealCore only",
    "blend": "RealCore + chunk blend",
    "rtc_hard": "RealCore + hard masking",
    "rtc": "RealCore + RTC (reference)",
    "rtc_paper": "RealCore + RTC (paper)",
    "rtc_fallback": "RealCore + RTC, synchronous beyond the soft region",
    "rtc_sg": "RealCore + RTC (stop-gradient)",
}
# how each execution joins a new chunk to the plan it replaces
JOINS: dict[str, str] = {
    "sync": "none",
    "realcore": "switch",
    "blend": "blend",
    "rtc_hard": "hard",
    "rtc": "guided",
    "rtc_paper": "guided",
    "rtc_fallback": "guided",
    "rtc_sg": "guided",
}


def check_execution(execution: str) -> str:
    if execution not in EXECUTIONS:
        raise ValueError(f"execution must be one of {list(EXECUTIONS)}, got {execution!r}")
    return execution


@dataclass(frozen=True)
class RTCConfig:
    """The numbers of the RTC contract (module docstring); which join is used is the execution's.

    ``horizon`` H; ``execution_horizon`` s (a chunk is requested with H - s actions left);
    ``inference_delay`` d, the delay assumed before any latency has been measured (the paper's
    173.7 ms at 20 Hz: 4); ``adaptive``: request earlier (d + 1 left) when the measured delay
    reaches H - s; ``schedule`` of the soft weights; ``max_guidance_weight`` beta (reference 5);
    ``overlap``: soft actions guided after the frozen d (None: all that the old plan still has);
    ``blend_overlap`` / ``blend_max_weight``: the ``blend`` baseline; ``fallback``: run a
    query synchronously when its delay does not fit (module docstring; ``ChunkExecutor.mode``).
    """

    horizon: int = 16
    execution_horizon: int = 6
    inference_delay: int = 4
    adaptive: bool = True
    schedule: str = "exp"
    max_guidance_weight: float = 5.0
    overlap: int | None = None
    blend_overlap: int = 4
    blend_max_weight: float = 0.5
    fallback: bool = False
    guidance: str = "vjp"  # "identity": stop-gradient guidance (``guidance.GUIDANCE``)

    def __post_init__(self):
        h, s, d = self.horizon, self.execution_horizon, self.inference_delay
        checks = [
            (h >= 1, "horizon", "must be >= 1"),
            (d >= 0, "inference_delay", "must be >= 0"),
            (d <= s <= h - d, "execution_horizon", f"needs d <= s <= H - d (d={d}, s={s}, H={h})"),
            (self.schedule in SCHEDULES, "schedule", f"must be one of {SCHEDULES}"),
            (self.max_guidance_weight > 0, "max_guidance_weight", "must be > 0"),
            (self.overlap is None or self.overlap >= 1, "overlap", "must be None or >= 1"),
            (0 <= self.blend_overlap <= h, "blend_overlap", f"must lie in [0, horizon={h}]"),
            (0 <= self.blend_max_weight <= 1, "blend_max_weight", "must lie in [0, 1]"),
            (self.guidance in GUIDANCE, "guidance", f"must be one of {GUIDANCE}"),
        ]
        for ok, name, why in checks:
            if not ok:
                raise ValueError(f"RTCConfig.{name}={getattr(self, name)!r} {why}")

    @classmethod
    def reference(cls, **kw) -> RTCConfig:
        """Black et al.'s settings: beta 5, the whole soft region guided."""
        return cls(**kw)

    @classmethod
    def paper(cls, **kw) -> RTCConfig:
        """The paper's robot: guidance weight capped at 0.5 over a 4-step overlap."""
        return cls(**{"max_guidance_weight": 0.5, "overlap": 4, **kw})

    @classmethod
    def for_execution(cls, execution: str, **kw) -> RTCConfig:
        """The default numbers of an execution: ``paper()`` for ``rtc_paper``, ``reference()``
        with ``fallback`` for ``rtc_fallback``, with the stop-gradient guidance for ``rtc_sg``,
        else ``reference()``."""
        check_execution(execution)
        if execution == "rtc_paper":
            return cls.paper(**kw)
        if execution == "rtc_fallback":
            return cls.reference(**{"fallback": True, **kw})
        if execution == "rtc_sg":
            return cls.reference(**{"guidance": "identity", **kw})
        return cls.reference(**kw)

    def fits(self, delay: int) -> bool:
        """Whether a query of ``delay`` control steps leaves the contract's soft region
        non-empty when requested at H - s actions left: d < H - s."""
        return delay < self.horizon - self.execution_horizon

    def request_at(self, delay: int | None = None) -> int:
        """Request the next chunk when at most this many actions are left: H - s, or d + 1 when
        ``adaptive`` and the delay d no longer fits in H - s (capped at H)."""
        n = self.horizon - self.execution_horizon
        if self.adaptive and delay is not None and delay >= n:
            n = delay + 1
        return min(n, self.horizon)

    def to_dict(self) -> dict:
        return asdict(self)

    def replace(self, **kw) -> RTCConfig:
        return replace(self, **kw)


@dataclass(frozen=True)
class RTCPrefix:
    """What a guided or hard-masked query needs: the previous plan aligned with the new chunk.

    ``actions`` (H, A) in robot units: index i is the old plan's action for the same step as the
    new chunk's index i (zeros where the old plan has nothing); ``planned`` how many are real;
    ``delay`` d frozen actions; ``end`` where the weights reach 0; ``join`` ``guided`` | ``hard``.
    """

    actions: np.ndarray
    planned: int
    delay: int
    end: int
    join: str
    schedule: str = "exp"
    max_guidance_weight: float = 5.0
    guidance: str = "vjp"

    @property
    def horizon(self) -> int:
        return len(self.actions)

    @property
    def weights(self) -> torch.Tensor:
        """(H,) 1 on the d frozen actions, decaying to 0 at ``end``, 0 after."""
        return prefix_weights(self.delay, self.end, self.horizon, self.schedule)

    @property
    def soft(self) -> int:
        """Actions guided with a weight strictly between the frozen prefix and the free tail."""
        return max(0, self.end - self.delay)


def make_prefix(
    previous: np.ndarray, delay: int, rtc: RTCConfig, join: str = "guided"
) -> RTCPrefix | None:
    """The prefix of a query made now: ``previous`` (n, A) are the old plan's actions for the
    steps from this observation on (``ActionQueue.remaining()``), ``delay`` the control steps the
    query is expected to take. None when there is no old plan (nothing to join)."""
    if join not in ("guided", "hard"):
        raise ValueError(f"a prefix joins by 'guided' or 'hard', got {join!r}")
    prev = np.asarray(previous, dtype=np.float64)
    if prev.ndim != 2:
        raise ValueError(f"previous must be (n, A) planned actions, got shape {prev.shape}")
    h = rtc.horizon
    n = min(len(prev), h)
    if n == 0:
        return None
    if not np.isfinite(prev[:n]).all():
        raise ValueError("the previous plan holds non-finite actions: it cannot guide a chunk")
    d = max(0, min(int(delay), n))
    end = n if rtc.overlap is None else min(n, d + rtc.overlap)
    y = np.zeros((h, prev.shape[1]), dtype=np.float64)
    y[:n] = prev[:n]
    return RTCPrefix(y, n, d, end, join, rtc.schedule, rtc.max_guidance_weight, rtc.guidance)
