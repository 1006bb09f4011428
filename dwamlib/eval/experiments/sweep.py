"""Experiment ``sweep``: the full variant trained per motion setting (history length K, stride
Delta, rendering scale; ``dwamlib.train.pipeline.run_motion_sweep``) on the ablation's protocol.

Per setting: the success block and what its training data is (``data_facts``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dwamlib.dataset import DemoDataset
from dwamlib.eval.experiments.ablation import run_sync, strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import MS, SR, TRIALS, Column
from dwamlib.eval.tables import table as _table
from dwamlib.train.pipeline import load_sweep

GROUPS = {  # rows of the sensitivity table, each through the base setting
    "history length K": ("K2", "base", "K8"),
    "stride Delta": ("D2", "base", "D8"),
    "rendering scale": ("p95", "base", "fixed"),
}


def data_facts(data: Path) -> dict:
    """What a sweep setting's training data is: K, Delta, the rendering scale, and the share of
    history intervals that are valid over the training windows (short episodes and long
    histories leave the first ones before the episode's start), from the descriptor statistics'
    count of valid intervals (fitted on exactly those windows)."""

    ds = DemoDataset(data, "train")
    m = ds.motion_cfg
    return {
        "K": m.history_count,
        "Delta": m.policy_stride,
        "scale": m.scale_label,
        "valid_intervals": ds.descriptor_stats.count / (m.history_count * ds.lengths().sum()),
    }


def inputs(runs: Path) -> dict:
    """{"policies": {setting: policy folder}, "data": {setting: its dataset}}."""

    policies, data = load_sweep(runs)
    return {"policies": policies, "data": data}


def run(protocol: Protocol, policies: dict[str, Path], data: dict[str, Path]) -> dict:
    """``data`` maps each setting to its training dataset."""
    blocks = run_sync(
        {f"sweep/{n}": p for n, p in policies.items()}, protocol, "sweep.jsonl", "motion sweep"
    )
    return {n: {**strip(blocks[f"sweep/{n}"]), **data_facts(data[n])} for n in policies}


def _ordered(result: dict) -> dict:
    return {
        f"{group} | {n}": result[n] for group, names in GROUPS.items() for n in names if n in result
    }


def table(result: dict) -> str:
    cols = [
        Column("varied | setting", lambda n, _: n),
        Column("K", lambda _, b: str(b["K"])),
        Column("Delta", lambda _, b: str(b["Delta"])),
        Column("scale", lambda _, b: str(b["scale"])),
        SR,
        TRIALS,
        MS,
        Column("valid intervals", lambda _, b: f"{100 * b['valid_intervals']:.0f} %"),
    ]
    return _table(_ordered(result), cols)


def summary(result: dict) -> dict:
    return {"history_sweep": result}


def figure(result: dict):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.2))
    axes = fig.subplots(1, len(GROUPS), sharey=True)
    for ax, (group, names) in zip(axes, GROUPS.items(), strict=True):
        names = [n for n in names if n in result]
        x = np.arange(len(names))
        ax.bar(x - 0.2, [result[n]["ms"] for n in names], 0.4, label="manipulation score")
        ax.bar(x + 0.2, [result[n]["sr"] for n in names], 0.4, label="success rate %")
        ax.set_xticks(x, names)
        ax.set_title(group, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.suptitle("full variant per motion setting (synchronous protocol)", fontsize=10)
    fig.tight_layout()
    return fig
