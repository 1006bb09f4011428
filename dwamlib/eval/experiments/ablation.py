"""Experiment ``ablation``: the two motion paths (the paper's ablation table).

static, flow_only, kinematic_only and full on the 12 tasks under the synchronous protocol (the
world frozen while the policy infers, 16 actions per query); the paper: 22.7 / 27.2 / 30.5 /
38.2 % on DOMINO, 25.0 / 36.25 / 40.0 / 46.67 % in the real world. Where a recipe folder built
them, its extension rows join the table (``full_past``: full with an estimator of the raw past
frames, motion from outside the paper's channels), each with its sign test against full.
``run_sync`` is the protocol itself, shared by the RGB control and the motion sweep.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import Column, success_table
from dwamlib.model.config import VARIANTS
from dwamlib.recipe import EXTENSIONS
from dwamlib.rollout import EvalConfig, evaluate, summarise
from dwamlib.train.pipeline import policy_dirs
from dwamlib.utils.stats import paired_outcomes

PAPER = {  # SR %: (DOMINO, real world)
    "static": (22.7, 25.0),
    "flow_only": (27.2, 36.25),
    "kinematic_only": (30.5, 40.0),
    "full": (38.2, 46.67),
}
KEEP = ("successes", "trials", "sr", "sr_ci95", "ms")


def strip(block: dict) -> dict:
    """The fields of a success block that the summary keeps."""
    return {k: block[k] for k in KEEP}


def paper_column(names) -> dict[str, str]:
    return {v: f"{PAPER[v][0]} / {PAPER[v][1]}" for v in names if v in PAPER}


def run_sync(
    policies: dict[str, Path],
    protocol: Protocol,
    file: str = "ablation.jsonl",
    desc: str = "",
    instructions: str = "held_out",
) -> dict:
    """The synchronous protocol on ``policies`` (trials kept in ``protocol.out / file``):
    ``summarise``'s blocks per policy. ``instructions="train"`` gives the training phrasings
    instead of the held-out ones (a diagnostic: does the phrasing cost grasps?)."""
    rows = evaluate(
        policies,
        list(protocol.tasks),
        protocol.trials,
        EvalConfig(
            clock="frozen",
            execution="sync",
            max_seconds=protocol.max_seconds,
            instructions=instructions,
        ),
        out=protocol.out / file,
        workers=protocol.workers,
        desc=desc or "ablation",
    )
    return with_paired(summarise(rows), rows)


def with_paired(blocks: dict, rows: list[dict], reference: str = "full") -> dict:
    """``blocks`` with, for every policy but ``reference`` (where it ran), the exact sign test
    against it on the same tasks and seeds (``vs_full``: {pairs, a_only: the reference won
    alone, b_only: this one won alone, p})."""
    if reference not in blocks:
        return blocks
    ref = [r for r in rows if r["name"] == reference]
    for name, block in blocks.items():
        if name != reference:
            block[f"vs_{reference}"] = paired_outcomes(ref, [r for r in rows if r["name"] == name])
    return blocks


def inputs(runs: Path) -> dict:
    found = {v: p for v, p in policy_dirs(runs).items() if (p / "weights.safetensors").exists()}
    if not found:
        raise FileNotFoundError(f"no trained policies under {runs} (<variant>_s3/policy)")
    for name in EXTENSIONS:  # a recipe's extension rows beside the variants, where built
        p = Path(runs) / name / "policy"
        if (p / "weights.safetensors").exists():
            found[name] = p
    return {"policies": found}


def static_and_full(runs: Path) -> dict:
    """The inputs of the experiments that compare the static and the full variant."""

    pol = policy_dirs(runs)
    return {"policies": {"static": pol["static"], "full": pol["full"]}}


def run(protocol: Protocol, policies: dict[str, Path]) -> dict:
    return run_sync(policies, protocol)


def _vs_full(name: str, block: dict) -> str:
    v = block.get("vs_full")
    if v is None:
        return ""
    return f"{v['a_only']} vs {v['b_only']}, p = {v['p']:.2g}"


VS_FULL = Column("full alone vs this alone (sign test)", _vs_full)


def table(result: dict) -> str:
    return success_table(result, "variant", paper_column(result), [VS_FULL])


def summary(result: dict) -> dict:
    return {
        "ablation": {v: strip(b) for v, b in result.items()},
        "ablation_paired": {v: b["vs_full"] for v, b in result.items() if "vs_full" in b},
        "ablation_levels": {
            v: {lv: strip(x) for lv, x in b["levels"].items()} for v, b in result.items()
        },
        "ablation_tasks": {
            v: {t: strip(x) for t, x in b["tasks"].items()} for v, b in result.items()
        },
        "failures": {v: b["failures"] for v, b in result.items()},
    }


def figure(result: dict):
    from matplotlib.figure import Figure

    names = [v for v in VARIANTS if v in result] + [n for n in result if n not in VARIANTS]
    sr = [result[v]["sr"] for v in names]
    err = np.array(
        [
            [result[v]["sr"] - result[v]["sr_ci95"][0] for v in names],
            [result[v]["sr_ci95"][1] - result[v]["sr"] for v in names],
        ]
    )
    x = np.arange(len(names))
    fig = Figure(figsize=(6.5, 3.6))
    ax = fig.subplots()
    ax.bar(x - 0.2, sr, 0.4, yerr=err, capsize=4, label="dwamlib tiny (sim, 95% CI)")
    ax.bar(x + 0.2, [PAPER.get(v, (0,))[0] for v in names], 0.4, alpha=0.6, label="paper, DOMINO")
    ax.set_xticks(x, names)
    ax.set(ylabel="success rate %", title="ablation of the two motion paths")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
