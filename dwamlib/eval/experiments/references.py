"""Experiment ``references``: the reference policies on the ablation's protocol.

``oracle_state`` (the privileged-state ceiling of the demonstrations), its motion-blind twin
``oracle_state_no_velocity``, ``oracle_token`` (what DynamicWAM's target estimate carries)
and plain image behaviour cloning ``bc_image``
(``dwamlib.baselines``), trained on the same demonstrations and evaluated on the same seeds,
clock and execution as the four variants, so their rows stand above and below them.
"""

from __future__ import annotations

from pathlib import Path

from dwamlib.baselines import REFERENCES
from dwamlib.eval.experiments.ablation import run_sync, strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import success_table


def reference_dirs(runs: Path) -> dict[str, Path]:
    """{reference: its policy folder} under a pipeline run (``runs/references/<name>/policy``)."""
    return {n: Path(runs) / "references" / n / "policy" for n in REFERENCES}


def inputs(runs: Path) -> dict:
    found = {n: p for n, p in reference_dirs(runs).items() if (p / "meta.json").exists()}
    if not found:
        raise FileNotFoundError(
            f"no trained reference under {Path(runs) / 'references'}: train them with "
            "dwamlib.baselines.train_reference (reproduce does)"
        )
    return {"policies": found}


def run(protocol: Protocol, policies: dict[str, Path]) -> dict:
    blocks = run_sync(policies, protocol, "references.jsonl", "references")
    return {
        n: {**strip(b), "levels": {k: strip(v) for k, v in b["levels"].items()}}
        for n, b in blocks.items()
    }


def table(result: dict) -> str:
    return success_table(result, "reference")


def summary(result: dict) -> dict:
    return {"references": {n: strip(b) for n, b in result.items()}}
