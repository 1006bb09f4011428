"""The execution ablation: synchronous vs RealCore vs RealCore + RTC on the same policy.

The paper's "Effect of Real-Time Execution Components" (its real-world table: 37.50 / 42.08 / 46.67
SR; the last row is its robot's RTC, ``rtc_paper`` here, beside the reference ``rtc``). Every
episode runs under the simulator's realtime clock (the world moves while the policy thinks) with a
measured or an injected latency, on seeds disjoint from training and with held-out instructions
(``dwamlib.eval.evaluate``). Rows: successes / trials with the Wilson 95 % interval, manipulation
score, idle ticks, the perception-execution gap, the timing offset and the chunk-boundary jerk and
the switch gap (``dwamlib.deploy.execution_metrics``). A guided query's injected latency is scaled
by its cost relative to an unguided one, measured once on this machine (one PyTorch thread, like
the trials) and kept beside the trials so that a rerun resumes them.
"""

from __future__ import annotations

import json
from pathlib import Path

from dwamlib.eval.rollout import EvalConfig, evaluate, summarise
from dwamlib.rtc import EXECUTIONS, JOINS
from dwamlib.utils.io import atomic_write_json

METRICS = (
    "idle_ticks",
    "latency_ms",
    "gap_ms",
    "timing_offset_ms",
    "boundary_jerk",
    "jerk",
    "switch_gap",
)
NAMES = EXECUTIONS
PAPER = {"sync": 37.50, "realcore": 42.08, "rtc_paper": 46.67}  # real-world, 12 tasks
ROWS = ("sync", "realcore", "rtc", "rtc_paper")


def guided_cost_of(policy_folder: str | Path, keep: str | Path | None = None) -> float:
    """A guided query's latency over an unguided one for this policy on this machine, with one
    PyTorch thread (the trials' setting); ``keep`` (.json) stores it, and a later call reads it
    back instead of measuring again (a resumed evaluation keeps its configuration)."""
    import torch

    from dwamlib.deploy.core import measure_guided_cost
    from dwamlib.policy import Policy

    path = None if keep is None else Path(keep)
    if path is not None and path.exists():
        saved = json.loads(path.read_text())
        if saved.get("policy") == str(policy_folder):
            return float(saved["guided_cost"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ratio = measure_guided_cost(Policy.load(policy_folder), repeats=5)
    finally:
        torch.set_num_threads(threads)
    if path is not None:
        atomic_write_json(path, {"policy": str(policy_folder), "guided_cost": ratio})
    return ratio


def execution_ablation(
    policy_folder: str | Path,
    tasks: list[str],
    trials: int = 5,
    *,
    latency: float | None = None,
    executions: tuple[str, ...] = ROWS,
    guided_cost: float | None = None,
    max_seconds: float | None = None,
    workers: int | None = None,
    out: str | Path | None = None,
    rows_file: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """{"latency": ..., "execution": {mode: summary + metrics}, "rows": [...]}.

    ``latency`` None: each query's measured wall time; a number (s): injected for every query.
    ``guided_cost``: a guided query's latency relative to an unguided one (None: measured, see
    ``guided_cost``). ``rows_file`` (.jsonl) makes the run resumable; ``out`` receives the result
    as JSON.
    """
    rows = []
    if guided_cost is None and latency and any(JOINS[e] == "guided" for e in executions):
        keep = None if rows_file is None else Path(rows_file).with_suffix(".guided_cost.json")
        guided_cost = guided_cost_of(policy_folder, keep)
    for e in executions:
        cost = guided_cost if JOINS[e] == "guided" else None
        cfg = EvalConfig(
            clock="realtime",
            execution=e,
            latency=latency,
            max_seconds=max_seconds,
            guided_cost=cost,
        )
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
    summary = summarise(rows, by="name", extra=METRICS)
    for e, b in summary.items():  # the cost the guided rows paid in latency
        b["guided_cost"] = guided_cost if JOINS[e] == "guided" else None
    result = {
        "policy": str(policy_folder),
        "latency": "measured" if latency is None else latency,
        "tasks": list(tasks),
        "trials_per_task": trials,
        "guided_cost": guided_cost,
        "execution": summary,
        "rows": rows,
    }
    if out is not None:
        atomic_write_json(Path(out), result)
    return result


def markdown_table(summary: dict) -> str:
    lines = [
        "| execution | SR % [95% CI] | successes / trials | MS | idle ticks | gap ms | "
        "offset ms | switch gap rad | boundary jerk rad/s^3 | paper SR % (real world) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, r in summary.items():
        lo, hi = r["sr_ci95"]
        lines.append(
            f"| {NAMES.get(mode, mode)} | {r['sr']:.1f} [{lo:.1f}, {hi:.1f}] | "
            f"{r['successes']} / {r['trials']} | {r['ms']:.1f} | {r['idle_ticks']:.1f} | "
            f"{r['gap_ms']:.0f} | {r['timing_offset_ms']:.0f} | "
            f"{r.get('switch_gap', float('nan')):.4f} | "
            f"{r['boundary_jerk']:.0f} | "
            f"{PAPER.get(mode, '-')} |"
        )
    return "\n".join(lines)
