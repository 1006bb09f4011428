"""Experiment ``rgb``: a control the paper does not run.

``rgb_history`` (the past head frames at the history endpoints in place of the flow renderings,
same geometry, no kinematic tokens) against ``flow_only``, on the ablation's seeds and protocol
(whose trials it reuses).
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.eval.experiments.ablation import run_sync, strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import success_table
from dwamlib.train.pipeline import policy_dirs

PAIR = ("flow_only", "rgb_history")  # what the control replaces, and the control


def inputs(runs: Path) -> dict:
    return {"policies": policy_dirs(runs, PAIR)}


def run(protocol: Protocol, policies: dict[str, Path]) -> dict:
    return {n: strip(b) for n, b in run_sync(policies, protocol, desc="rgb control").items()}


def table(result: dict) -> str:
    return success_table(result, "policy")


def summary(result: dict) -> dict:
    return {"rgb_control": result}
