"""Experiment ``execution``: synchronous vs RealCore vs RealCore + RTC on the same policy.

The paper's "Effect of Real-Time Execution Components" (its real-world table: 37.50 / 42.08 / 46.67
SR; the last row is its robot's RTC, ``rtc_paper`` here, beside the reference ``rtc``). Every
episode runs under the simulator's realtime clock (the world moves while the policy thinks) with
the protocol's injected latency (None: each query's measured one), on seeds disjoint from training
and with held-out instructions. Rows: successes / trials with the Wilson 95 % interval,
manipulation score, idle ticks, the perception-execution gap, the timing offset, the chunk-boundary
jerk and the switch gap (``dwamlib.deploy.execution_metrics``). A guided query's injected latency
is scaled by its cost relative to an unguided one, measured once on this machine (one PyTorch
thread, like the trials) and kept beside the trials so that a rerun resumes them.

Beside the paper's rows: ``rtc_sg`` (RTC with the stop-gradient guidance, no backward pass) and
``realcore+filter`` / ``rtc+filter``, the same executions with the command filter a real arm's
runtime applies (``SafetyLayer(limit_acceleration=True)``: the FR3's acceleration and jerk
limits, ``dwamlib.fr3``). Every row but ``sync`` carries the exact sign test against the row it
changes (``VERSUS``) on the same seeds.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from dwamlib.deploy.executor import measure_guided_cost
from dwamlib.eval.experiments.ablation import strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import MS, SR, TRIALS, Column, number, paper
from dwamlib.eval.tables import table as _table
from dwamlib.rollout import EvalConfig, evaluate, load_any_policy, summarise
from dwamlib.rtc import EXECUTIONS, JOINS, RTCConfig
from dwamlib.train.pipeline import policy_dirs
from dwamlib.utils.io import atomic_write_json
from dwamlib.utils.stats import paired_outcomes

METRICS = (
    "idle_ticks",
    "latency_ms",
    "gap_ms",
    "timing_offset_ms",
    "boundary_jerk",
    "jerk",
    "switch_gap",
)
PAPER = {"sync": 37.50, "realcore": 42.08, "rtc_paper": 46.67}  # real-world, 12 tasks
ROWS = ("sync", "realcore", "rtc", "rtc_sg", "rtc_paper")
FILTERED = ("realcore", "rtc")  # rows run again with the command filter, as "<row>+filter"
# the row each row is compared with by the paired sign test: what it changes
VERSUS = {
    "realcore": "sync",
    "rtc": "realcore",
    "rtc_sg": "rtc",
    "rtc_paper": "rtc",
    "realcore+filter": "realcore",
    "rtc+filter": "rtc",
}


def _cost_key(guidance: str) -> str:
    return "guided_cost" if guidance == "vjp" else f"guided_cost_{guidance}"


def guided_cost_of(
    policy_folder: str | Path, keep: str | Path | None = None, guidance: str = "vjp"
) -> float:
    """A guided query's latency over an unguided one for this policy on this machine, with one
    PyTorch thread (the trials' setting), for the ``guidance`` mode (``vjp`` or the
    stop-gradient ``identity``); ``keep`` (.json) stores it, and a later call reads it back
    instead of measuring again (a resumed evaluation keeps its configuration)."""

    path = None if keep is None else Path(keep)
    saved = json.loads(path.read_text()) if path is not None and path.exists() else {}
    if saved.get("policy") != str(policy_folder):
        saved = {"policy": str(policy_folder)}
    if _cost_key(guidance) in saved:
        return float(saved[_cost_key(guidance)])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = load_any_policy(policy_folder)
        rtc = RTCConfig(horizon=policy.cfg.chunk, guidance=guidance)
        ratio = measure_guided_cost(policy, rtc, repeats=5)
    finally:
        torch.set_num_threads(threads)
    if path is not None:
        atomic_write_json(path, {**saved, _cost_key(guidance): ratio})
    return ratio


def execution_ablation(
    policy_folder: str | Path,
    protocol: Protocol,
    *,
    executions: tuple[str, ...] = ROWS,
    filtered: tuple[str, ...] = FILTERED,
    measured_latency: bool = False,
    guided_cost: float | None = None,
    file: str = "execution.jsonl",
    progress: bool = True,
) -> dict:
    """{"latency": ..., "execution": {row: summary + metrics}, "rows": [...]}.

    The latency injected per query is ``protocol.latency`` (``measured_latency=True``: each
    query's measured wall time instead). ``guided_cost``: a guided query's latency relative to an
    unguided one (None: measured once per guidance mode, kept beside the trials). ``filtered``:
    the executions (of ``executions``) run again with the command filter, as rows
    ``"<execution>+filter"``. A row's ``vs`` is its sign test against ``VERSUS[row]`` where both
    ran.
    """
    unknown = sorted(set(filtered) - set(executions))
    if unknown:
        raise ValueError(f"filtered rows {unknown} are not among the executions {executions}")

    latency = None if measured_latency else protocol.latency
    rows_file = protocol.out / file
    guidance = {e: RTCConfig.for_execution(e).guidance for e in executions}
    costs: dict[str, float | None] = {}
    for e in executions:
        if JOINS[e] != "guided":
            costs[e] = None
        elif guided_cost is not None or not latency:
            costs[e] = guided_cost
        else:
            keep = rows_file.with_suffix(".guided_cost.json")
            costs[e] = guided_cost_of(policy_folder, keep, guidance[e])
    rows = []
    runs = [(e, e, False) for e in executions] + [(f"{e}+filter", e, True) for e in filtered]
    for row, e, command_filter in runs:
        cfg = EvalConfig(
            clock="realtime",
            execution=e,
            latency=latency,
            max_seconds=protocol.max_seconds,
            guided_cost=costs[e],
            command_filter=command_filter,
        )
        rows += evaluate(
            {row: policy_folder},
            list(protocol.tasks),
            protocol.trials,
            cfg,
            out=rows_file,
            workers=protocol.workers,
            progress=progress,
            desc=f"execution {row}",
        )
    blocks = summarise(rows, by="name", extra=METRICS + ("limited",))
    by_row = {row: [r for r in rows if r["name"] == row] for row in blocks}
    for row, b in blocks.items():  # the cost the guided rows paid in latency
        b["guided_cost"] = costs.get(row.removesuffix("+filter"))
        ref = VERSUS.get(row)
        if ref in by_row:
            b["vs"] = {"row": ref, **paired_outcomes(by_row[ref], by_row[row])}
    return {
        "policy": str(policy_folder),
        "latency": "measured" if latency is None else latency,
        "tasks": list(protocol.tasks),
        "trials_per_task": protocol.trials,
        "guided_cost": costs.get("rtc", guided_cost),
        "guided_cost_identity": costs.get("rtc_sg"),
        "execution": blocks,
        "rows": rows,
    }


def inputs(runs: Path) -> dict:
    return {"policies": {"full": policy_dirs(runs)["full"]}}


def run(protocol: Protocol, policies: dict[str, Path]) -> dict:
    (folder,) = policies.values()
    return execution_ablation(folder, protocol)["execution"]


def table(result: dict) -> str:
    return _table(
        result,
        [
            Column("execution", _label),
            SR,
            TRIALS,
            MS,
            Column("idle ticks", number("idle_ticks")),
            Column("gap ms", number("gap_ms", ".0f")),
            Column("offset ms", number("timing_offset_ms", ".0f")),
            Column("switch gap rad", number("switch_gap", ".4f", "nan")),
            Column("boundary jerk rad/s^3", number("boundary_jerk", ".0f")),
            Column("joint commands filtered", number("limited", ".1f")),
            Column("vs (sign test: that row alone vs this alone)", _versus),
            paper(PAPER, "paper SR % (real world)"),
        ],
    )


def _label(row: str, _: dict) -> str:
    base = row.removesuffix("+filter")
    label = EXECUTIONS.get(base, base)
    return label if base == row else f"{label} + command filter"


def _versus(_: str, block: dict) -> str:
    v = block.get("vs")
    return "" if v is None else f"{v['row']}: {v['a_only']} vs {v['b_only']}, p = {v['p']:.2g}"


SUMMARY_EXTRA = ("idle_ticks", "boundary_jerk", "jerk", "switch_gap", "guided_cost", "vs")


def summary(result: dict) -> dict:
    return {
        "execution": {
            e: {
                **strip(b),
                **{k: b[k] for k in b if k.endswith("_ms") or k in SUMMARY_EXTRA},
            }
            for e, b in result.items()
        },
    }
