"""``Protocol``: the trial settings an experiment runs under.

Every experiment of the registry (``dwamlib.eval.experiments``) takes the policies it compares
and one ``Protocol``: the tasks, the trials per task and row (seeds ``EVAL_SEED_OFFSET + i``,
the same for every row), the folder that keeps the finished trials (so a rerun resumes), the
worker processes, an optional episode limit, and the injected latencies of the experiments that
run under the realtime clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from dwamlib.sim.tasks import TASKS
from dwamlib.utils.checks import is_count

PAPER_LATENCY = 0.1737  # s per query on an RTX 5090 (the paper)
LATENCIES = (0.0, 0.1, 0.2, 0.4)  # s: the latency study's points


@dataclass(frozen=True)
class Protocol:
    """Trial settings. ``out`` receives the trial rows (JSON lines, resumable)."""

    out: Path
    tasks: tuple[str, ...] = field(default_factory=lambda: tuple(TASKS))
    trials: int = 10  # per task and row
    workers: int | None = None  # processes (None: all cores)
    max_seconds: float | None = None  # episode limit (None: the task's 30 s)
    latency: float = PAPER_LATENCY  # s injected per query (the execution ablation)
    latencies: tuple[float, ...] = LATENCIES  # s (the latency study)

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "tasks", tuple(self.tasks))
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks:
            raise ValueError(f"Protocol: unknown or no tasks {unknown}; tasks: {list(TASKS)}")
        if not is_count(self.trials):
            raise ValueError(f"Protocol: trials must be an integer >= 1, got {self.trials!r}")
        if self.workers is not None and not is_count(self.workers):
            raise ValueError(
                f"Protocol: workers must be an integer >= 1 (None: every core), got "
                f"{self.workers!r}"
            )
        if not self.latencies:
            raise ValueError("Protocol: latencies must name at least one latency (s)")
        for what, v in [("latency", self.latency), *(("latencies", x) for x in self.latencies)]:
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Protocol: {what} must be finite seconds >= 0, got {v!r}")
        if self.max_seconds is not None and not (
            math.isfinite(self.max_seconds) and self.max_seconds > 0
        ):
            raise ValueError(f"Protocol: max_seconds must be > 0, got {self.max_seconds!r}")

    def with_(self, **changes) -> Protocol:
        return replace(self, **changes)
