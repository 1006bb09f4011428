"""The small shipped artefacts in ``data/``: tiny checkpoints stored in float16 with a manifest.

``ship(runs, data)`` copies the VAE, the teacher and the four Stage-3 policies of a pipeline run
(``<runs>/vae/final``, ``<runs>/teacher/final``, ``<runs>/<variant>_s3/policy``) to
``data/vae``, ``data/teacher``, ``data/policies/<variant>`` with float16 weights (and the
reference policies of ``<runs>/references/<name>/policy`` to ``data/references/<name>`` where
they exist), writes the descriptor statistics to ``data/descriptor_stats.json`` and a
``data/manifest.json`` with each file's SHA-256 and size, the producing command and the date;
``add_artefacts`` adds checkpoints to an existing ``data/`` and refreshes its manifest. The
budget is 80 MB in all: the competent recipe's four policies carry a target estimator of 2.4M
parameters each (12 MB a policy in float16, with its own copy of the 0.8M-parameter VAE), and the
teacher (16 MB) stays so that the recipe can distil from it on an empty checkout; the tiny
recipe's policies it replaced took 7.4 MB each within 60 MB.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from dwamlib.model.card import write_hub_files
from dwamlib.model.checkpoint import convert_checkpoint, load_checkpoint
from dwamlib.policy import Policy
from dwamlib.recipe import SHIPPED_TEACHER, SHIPPED_VAE
from dwamlib.train.pipeline import policy_dirs
from dwamlib.utils.io import atomic_write_json

BUDGET_BYTES = 80 * 1024 * 1024


def ship(
    runs: str | Path,
    data: str | Path = "data",
    command: str = "",
    summary: dict | None = None,
    recipe: dict | None = None,
) -> dict:
    """Copy a build's checkpoints into ``data`` (see the module docstring); with ``summary``
    (``results/summary.json``'s content) every shipped policy gets its model card and
    ``config.json`` (``write_cards``)."""
    runs, data = Path(runs), Path(data)
    sources = {"vae": runs / "vae" / "final", "teacher": runs / "teacher" / "final"}
    for name in ("vae", "teacher"):  # a recipe on the shipped VAE and teacher ships them again
        done = runs / name / "done.json"
        if not sources[name].exists() and done.exists():
            shipped = Path(json.loads(done.read_text())["result"]["shipped"])
            if not shipped.exists():  # a checkout that moved: the one this package ships
                shipped = SHIPPED_VAE if name == "vae" else SHIPPED_TEACHER
            sources[name] = shipped
    sources |= {f"policies/{v}": p for v, p in policy_dirs(runs).items()}
    for name, src in sources.items():
        if not (src / "weights.safetensors").exists():
            raise FileNotFoundError(f"{name}: {src} has no weights.safetensors (run the pipeline)")
    refs = runs / "references"
    if refs.is_dir():
        for folder in sorted(refs.glob("*/policy")):
            if (folder / "weights.safetensors").exists():
                sources[f"references/{folder.parent.name}"] = folder
    for name, src in sources.items():
        if Path(src).resolve() != (data / name).resolve():  # the shipped VAE stays as it is
            convert_checkpoint(src, data / name)
    _, meta = load_checkpoint(data / "policies" / "full")
    atomic_write_json(data / "descriptor_stats.json", meta["descriptor_stats"])
    if summary is not None:
        write_cards(data, summary, recipe)
    return write_manifest(data, command or "python -m dwamlib reproduce", str(runs))


def card_results(summary: dict, variant: str) -> dict | None:
    """A variant's measured block for its model card, from ``results/summary.json``'s
    ``ablation`` and ``ablation_levels`` entries (None where the ablation lacks it)."""
    if variant not in summary.get("ablation", {}):
        return None
    block = dict(summary["ablation"][variant])
    block["levels"] = summary.get("ablation_levels", {}).get(variant, {})
    meta = summary.get("meta", {})
    trials = meta.get("config", {}).get("ablation_trials")
    tasks = meta.get("config", {}).get("tasks", [])
    protocol = (
        f"The ablation of `python -m dwamlib reproduce` ({meta.get('date', 'undated')}): "
        f"{trials} trials per task on {len(tasks)} tasks, the test seeds 10000.. (the same for "
        "every variant), as `results/summary.json` records it. SR: success rate in percent "
        "with its 95 % Wilson interval; MS: manipulation score (0-100)."
    )
    return {"protocol": protocol, "summary": block}


def write_cards(data: str | Path, summary: dict, recipe: dict | None = None) -> None:
    """``config.json`` and ``README.md`` (``dwamlib.model.card``) beside every policy in
    ``data/policies``, with the numbers ``summary`` holds for it."""

    for folder in sorted((Path(data) / "policies").glob("*")):
        if (folder / "weights.safetensors").exists():
            policy = Policy.load(folder)
            write_hub_files(folder, policy, recipe, card_results(summary, policy.cfg.variant))


def add_artefacts(data: str | Path, sources: dict[str, str | Path], command: str) -> dict:
    """Add float16 copies of checkpoints (``{name under data/: checkpoint folder}``) to an
    existing ``data/`` and refresh its manifest (within the budget)."""
    data = Path(data)
    old = json.loads((data / "manifest.json").read_text())
    for name, src in sources.items():
        convert_checkpoint(src, data / name)
    note = f"{old.get('produced_by', '')}; then {command}"
    return write_manifest(data, note, old.get("source_runs", ""))


def write_manifest(data: Path, command: str, source_runs: str) -> dict:
    """Hash every file of ``data`` into ``data/manifest.json``; refuses to exceed the budget."""
    files = {}
    for f in sorted(data.rglob("*")):
        if f.is_file() and f.name != "manifest.json":
            b = f.read_bytes()
            files[str(f.relative_to(data))] = {
                "sha256": hashlib.sha256(b).hexdigest(),
                "bytes": len(b),
            }
    total = sum(v["bytes"] for v in files.values())
    if total > BUDGET_BYTES:
        raise ValueError(
            f"the artefacts take {total / 2**20:.1f} MB, over the "
            f"{BUDGET_BYTES / 2**20:.0f} MB budget"
        )
    manifest = {
        "produced_by": command,
        "source_runs": source_runs,
        "date": time.strftime("%Y-%m-%d"),
        "stored_dtype": "float16",
        "total_bytes": total,
        "files": files,
    }
    atomic_write_json(data / "manifest.json", manifest)
    return manifest


def verify(data: str | Path = "data") -> list[str]:
    """Files whose SHA-256 does not match the manifest (empty when all is well)."""
    data = Path(data)
    manifest = json.loads((data / "manifest.json").read_text())
    bad = []
    for name, info in manifest["files"].items():
        p = data / name
        if not p.exists() or hashlib.sha256(p.read_bytes()).hexdigest() != info["sha256"]:
            bad.append(name)
    return bad
