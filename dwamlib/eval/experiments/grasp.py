"""Diagnostic ``grasp``: when and how far from the target the full policy first shuts its
gripper, beside the scripted expert's pace on the same seeds.

A policy that closes at the demonstrations' time whatever the distance replays their schedule
instead of looking; one that trails the expert's approach is slow, not blind
(``dwamlib.eval.diagnostics.grasp_timing``, ``expert_approach``).
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.eval.diagnostics import expert_approach, grasp_timing
from dwamlib.eval.experiments.estimate import inputs as full
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import Column, number
from dwamlib.eval.tables import table as make_table
from dwamlib.rollout import DIAGNOSTIC_SECONDS, load_any_policy

MEDIANS = ("median_close_s", "median_close_cm", "median_closest_cm", "median_close_height_cm")


def inputs(runs: Path) -> dict:
    return full(runs)


def run(protocol: Protocol, policy: Path) -> dict:
    pol = load_any_policy(policy)
    tasks, seeds = list(protocol.tasks), protocol.trials
    return {
        "policy": str(policy),
        "full": grasp_timing(
            pol, tasks, seeds=seeds, max_seconds=protocol.max_seconds or DIAGNOSTIC_SECONDS
        ),
        "expert": expert_approach(tasks, seeds=seeds, hold_start=pol.hold_start),
    }


def _at(t: str):
    def cell(_: str, b: dict) -> str:
        v = b["median_approach_cm"].get(t)
        return "-" if v is None else f"{v:.1f}"

    return Column(f"distance at {float(t):g} s (median cm)", cell)


def table(result: dict) -> str:
    blocks = {"full": result["full"], "expert": result["expert"]}
    times = sorted(result["expert"]["median_approach_cm"], key=float)
    columns = [
        Column("who", lambda n, _: n),
        *(_at(t) for t in times),
        Column("first close (median s)", number("median_close_s", ".2f")),
        Column("distance at the close (median cm)", number("median_close_cm")),
        Column("target height at the close (median cm)", number("median_close_height_cm")),
    ]
    return make_table(blocks, columns)


def summary(result: dict) -> dict:
    full, expert = result["full"], result["expert"]
    return {
        "grasp": {
            "full": {k: full[k] for k in ("successes", "closed", *MEDIANS)}
            | {"median_approach_cm": full["median_approach_cm"]},
            "expert": {
                "median_approach_cm": expert["median_approach_cm"],
                "median_close_height_cm": expert["median_close_height_cm"],
            },
        }
    }
