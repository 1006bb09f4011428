"""Experiment ``visual``: in-distribution and each visual shift (background, object colour,
lighting) under the synchronous protocol, on the level-1 tasks in ``reproduce``.

Per policy: the success blocks, the out-of-distribution average and retention = OOD / ID, for the
success rate and the manipulation score (None where the in-distribution value is 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dwamlib.eval.experiments.ablation import static_and_full, strip
from dwamlib.eval.protocol import Protocol
from dwamlib.eval.tables import Column, name, number
from dwamlib.eval.tables import table as _table
from dwamlib.rollout import EvalConfig, evaluate, summarise
from dwamlib.sim.scene import SHIFT_NAMES
from dwamlib.sim.tasks import TASKS

SHIFTS = SHIFT_NAMES  # background, object_color, lighting (scene.VISUAL_SHIFTS)
LEVEL1 = tuple(t for t, spec in TASKS.items() if spec.level == 1)


def inputs(runs: Path) -> dict:
    return static_and_full(runs)


def run(protocol: Protocol, policies: dict[str, Path]) -> dict:
    out = {}
    for pname, folder in policies.items():
        res = {}
        for shift in (None, *SHIFTS):
            tag = f"{pname}/{shift or 'id'}"
            rows = evaluate(
                {tag: folder},
                list(protocol.tasks),
                protocol.trials,
                EvalConfig(
                    clock="frozen",
                    execution="sync",
                    visual_shift=shift,
                    max_seconds=protocol.max_seconds,
                ),
                out=protocol.out / "visual.jsonl",
                workers=protocol.workers,
                desc=f"visual {tag}",
            )
            res[shift or "id"] = strip(summarise(rows)[tag])
        for key in ("sr", "ms"):
            ood = float(np.mean([res[s][key] for s in SHIFTS]))
            res[f"ood_{key}"] = ood
            res[f"retention_{key}"] = ood / res["id"][key] if res["id"][key] > 0 else None
        out[pname] = res
    return out


def table(result: dict) -> str:
    def sub(shift, key, fmt=".1f"):
        return lambda _, r: format(r[shift][key], fmt)

    cols = [
        name("policy"),
        Column(
            "ID SR %",
            lambda _, r: f"{r['id']['sr']:.1f} ({r['id']['successes']}/{r['id']['trials']})",
        ),
        *(Column(f"{s} SR %", sub(s, "sr")) for s in SHIFTS),
        Column("OOD SR %", number("ood_sr")),
        Column("retention SR", number("retention_sr", ".2f")),
        Column("ID MS", sub("id", "ms")),
        Column("OOD MS", number("ood_ms")),
        Column("retention MS", number("retention_ms", ".2f")),
    ]
    return _table(result, cols)


def summary(result: dict) -> dict:
    return {"visual_shifts": result}
