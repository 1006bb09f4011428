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
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from dwamlib.deploy.executor import measure_guided_cost
from dwamlib.eval.experiments.ablation import strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import MS, SR, TRIALS, Column, name, number, paper
from dwamlib.eval.tables import table as _table
from dwamlib.rollout import EvalConfig, evaluate, load_any_policy, summarise
from dwamlib.rtc import EXECUTIONS, JOINS, RTCConfig
from dwamlib.train.pipeline import policy_dirs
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
PAPER = {"sync": 37.50, "realcore": 42.08, "rtc_paper": 46.67}  # real-world, 12 tasks
ROWS = ("sync", "realcore", "rtc", "rtc_sg", "rtc_paper")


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
    measured_latency: bool = False,
    guided_cost: float | None = None,
    file: str = "execution.jsonl",
    progress: bool = True,
) -> dict:
    """{"latency": ..., "execution": {mode: summary + metrics}, "rows": [...]}.

    The latency injected per query is ``protocol.latency`` (``measured_latency=True``: each
    query's measured wall time instead). ``guided_cost``: a guided query's latency relative to an
    unguided one (None: measured once per guidance mode, kept beside the trials).
    """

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
    for e in executions:
        cfg = EvalConfig(
            clock="realtime",
            execution=e,
            latency=latency,
            max_seconds=protocol.max_seconds,
            guided_cost=costs[e],
        )
        rows += evaluate(
            {e: policy_folder},
            list(protocol.tasks),
            protocol.trials,
            cfg,
            out=rows_file,
            workers=protocol.workers,
            progress=progress,
            desc=f"execution {e}",
        )
    blocks = summarise(rows, by="name", extra=METRICS)
    for e, b in blocks.items():  # the cost the guided rows paid in latency
        b["guided_cost"] = costs.get(e)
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
            name("execution", EXECUTIONS),
            SR,
            TRIALS,
            MS,
            Column("idle ticks", number("idle_ticks")),
            Column("gap ms", number("gap_ms", ".0f")),
            Column("offset ms", number("timing_offset_ms", ".0f")),
            Column("switch gap rad", number("switch_gap", ".4f", "nan")),
            Column("boundary jerk rad/s^3", number("boundary_jerk", ".0f")),
            paper(PAPER, "paper SR % (real world)"),
        ],
    )


SUMMARY_EXTRA = ("idle_ticks", "boundary_jerk", "jerk", "switch_gap", "guided_cost")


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
