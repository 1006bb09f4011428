"""Diagnostic ``open_loop``: the full policy's open-loop error on demonstration windows.

The mean absolute joint error (rad) of its sampled chunks against the demonstrated ones at
random window boundaries of the training and the validation split, over every valid step and
over the first 4, with its own estimate and with the true target state in its state token
(``dwamlib.eval.diagnostics.open_loop_error``). Higher on validation than on training windows:
the policy overfits; level: it underfits, or its inputs fall short.
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.eval.diagnostics import open_loop_error
from dwamlib.eval.experiments.estimate import inputs as full
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import Column, number
from dwamlib.eval.tables import table as make_table
from dwamlib.fr3 import CONTROL_DT
from dwamlib.rollout import load_any_policy

WINDOWS_PER_TRIAL = 8  # windows per split for each of the protocol's trials per task
SPLITS = ("train", "validation")


def inputs(runs: Path) -> dict:
    return {**full(runs), "data": Path(runs) / "demos"}


def run(protocol: Protocol, policy: Path, data: Path) -> dict:
    pol = load_any_policy(policy)
    windows = WINDOWS_PER_TRIAL * protocol.trials
    first = int(round(pol.hold_start / CONTROL_DT))  # past the start hold, where it queries
    out = {}
    for truth in (False, True):
        for split in SPLITS:
            key = f"{split}{' (true target)' if truth else ''}"
            out[key] = open_loop_error(pol, data, split, windows, truth=truth, first_step=first)
    return {"policy": str(policy), "data": str(data), "rows": out}


def table(result: dict) -> str:
    columns = [
        Column("windows", lambda n, b: f"{n}: {b['windows']}"),
        Column("joint error, whole chunk (rad)", number("mae_rad", ".4f")),
        Column("joint error, first 4 actions (rad)", number("mae_first4_rad", ".4f")),
    ]
    return make_table(result["rows"], columns)


def summary(result: dict) -> dict:
    keep = ("windows", "mae_rad", "mae_first4_rad")
    return {"open_loop": {n: {k: b[k] for k in keep} for n, b in result["rows"].items()}}
