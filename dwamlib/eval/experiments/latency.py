"""Experiment ``latency``: success against injected inference latency.

static and full (and any other policy given), synchronous execution and RTC, under the realtime
clock at each of ``protocol.latencies``: the world moves on while the robot holds, so a slow
synchronous policy falls behind a moving target; RTC pays its measured guided cost.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dwamlib.eval.experiments.ablation import static_and_full, strip
from dwamlib.eval.experiments.execution import guided_cost_of
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import SR, TRIALS, name
from dwamlib.eval.tables import table as _table
from dwamlib.rollout import EvalConfig, evaluate, is_reference, summarise

EXECUTIONS = ("sync", "rtc")


def inputs(runs: Path) -> dict:
    return static_and_full(runs)


def run(
    protocol: Protocol,
    policies: dict[str, Path],
    executions: dict[str, tuple[str, ...]] | None = None,
) -> dict:
    """{policy: {execution: {latency (str, s): success block}}}. ``executions`` gives a policy
    other executions than its default: ``EXECUTIONS``, or synchronous alone for a reference
    policy (it has no sampler to guide, so RTC would be RealCore); the guided cost is measured
    only where RTC runs."""
    unknown = {e for es in (executions or {}).values() for e in es} - set(EXECUTIONS)
    if unknown:
        raise ValueError(f"latency: unknown executions {sorted(unknown)}; known: {EXECUTIONS}")
    out = {}
    for pname, folder in policies.items():
        default = ("sync",) if is_reference(folder) else EXECUTIONS
        modes = (executions or {}).get(pname, default)
        cost = None
        if "rtc" in modes:
            cost = guided_cost_of(folder, protocol.out / f"latency_{pname}.guided_cost.json")
        for e in modes:
            for lat in protocol.latencies:
                cfg = EvalConfig(
                    clock="realtime",
                    execution=e,
                    latency=lat,
                    max_seconds=protocol.max_seconds,
                    guided_cost=cost if e == "rtc" else None,
                )
                tag = f"{pname}/{e}/{lat}"
                rows = evaluate(
                    {tag: folder},
                    list(protocol.tasks),
                    protocol.trials,
                    cfg,
                    out=protocol.out / "latency.jsonl",
                    workers=protocol.workers,
                    desc=f"latency {pname} {e} {lat}",
                )
                block = strip(summarise(rows)[tag])
                out.setdefault(pname, {}).setdefault(e, {})[str(lat)] = block
    return out


def table(result: dict) -> str:
    flat = {
        f"{p} / {e} / {1e3 * float(lat):.0f} ms": b
        for p, modes in result.items()
        for e, pts in modes.items()
        for lat, b in sorted(pts.items(), key=lambda kv: float(kv[0]))
    }
    return _table(flat, [name("policy / execution / latency"), SR, TRIALS])


def summary(result: dict) -> dict:
    return {"latency_study": result}


def figure(result: dict):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 3.6))
    ax = fig.subplots()
    for pname, modes in result.items():
        for e, pts in modes.items():
            lat = sorted(pts, key=float)
            ax.errorbar(
                [1e3 * float(v) for v in lat],
                [pts[v]["sr"] for v in lat],
                yerr=np.array(
                    [
                        [pts[v]["sr"] - pts[v]["sr_ci95"][0] for v in lat],
                        [pts[v]["sr_ci95"][1] - pts[v]["sr"] for v in lat],
                    ]
                ),
                marker="o",
                capsize=3,
                label=f"{pname}, {e}",
            )
    ax.set(
        xlabel="injected inference latency (ms)",
        ylabel="success rate %",
        title="success against latency (realtime clock)",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
