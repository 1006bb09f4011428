"""The execution ablation: synchronous vs RealCore vs RealCore + RTC on the same policy.

The paper's "Effect of Real-Time Execution Components" (its real-world table: 37.50 / 42.08 /
46.67 SR). Every episode runs under the simulator's realtime clock (the world moves while the
policy thinks) with a measured or an injected latency, on seeds disjoint from training and with
held-out instructions (``dwamlib.eval.evaluate``). Rows: successes / trials with the Wilson 95 %
interval, manipulation score, idle ticks, the perception-execution gap, the timing offset and the
chunk-boundary jerk (``dwamlib.deploy.execution_metrics``).
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.eval.rollout import EvalConfig, evaluate, summarise
from dwamlib.utils.io import atomic_write_json

METRICS = ("idle_ticks", "latency_ms", "gap_ms", "timing_offset_ms", "boundary_jerk", "jerk")
NAMES = {"sync": "synchronous", "realcore": "RealCore only", "rtc": "RealCore + RTC"}
PAPER = {"sync": 37.50, "realcore": 42.08, "rtc": 46.67}  # real-world, 12 tasks


def execution_ablation(
    policy_folder: str | Path,
    tasks: list[str],
    trials: int = 5,
    *,
    latency: float | None = None,
    executions: tuple[str, ...] = ("sync", "realcore", "rtc"),
    max_seconds: float | None = None,
    workers: int | None = None,
    out: str | Path | None = None,
    rows_file: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """{"latency": ..., "execution": {mode: summary + metrics}, "rows": [...]}.

    ``latency`` None: each query's measured wall time; a number (s): injected for every query.
    ``rows_file`` (.jsonl) makes the run resumable; ``out`` receives the result as JSON.
    """
    rows = []
    for e in executions:
        cfg = EvalConfig(clock="realtime", execution=e, latency=latency, max_seconds=max_seconds)
        rows += evaluate(
            {e: policy_folder},
            tasks,
            trials,
            cfg,
            out=rows_file,
            workers=workers,
            progress=progress,
            desc=f"execution {e}",
        )
    result = {
        "policy": str(policy_folder),
        "latency": "measured" if latency is None else latency,
        "tasks": list(tasks),
        "trials_per_task": trials,
        "execution": summarise(rows, by="name", extra=METRICS),
        "rows": rows,
    }
    if out is not None:
        atomic_write_json(Path(out), result)
    return result


def markdown_table(summary: dict) -> str:
    lines = [
        "| execution | SR % [95% CI] | successes / trials | MS | idle ticks | gap ms | "
        "offset ms | boundary jerk rad/s^3 | paper SR % (real world) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, r in summary.items():
        lo, hi = r["sr_ci95"]
        lines.append(
            f"| {NAMES.get(mode, mode)} | {r['sr']:.1f} [{lo:.1f}, {hi:.1f}] | "
            f"{r['successes']} / {r['trials']} | {r['ms']:.1f} | {r['idle_ticks']:.1f} | "
            f"{r['gap_ms']:.0f} | {r['timing_offset_ms']:.0f} | {r['boundary_jerk']:.0f} | "
            f"{PAPER.get(mode, '-')} |"
        )
    return "\n".join(lines)
