"""Training checkpoints: everything needed to continue a run exactly where it stopped.

A checkpoint folder ``<run>/checkpoints/step_<k>/`` holds ``weights.safetensors`` (every module's
parameters and buffers, the optimiser's tensors, the RNG state) and ``meta.json`` (the stage, the
step, the configurations, the optimiser's scalar settings, normalisation and descriptor
statistics, the dataset fingerprint, the loss history). Both are written atomically, the folder's
name is published in ``<run>/checkpoints/latest`` last, and only the newest ``keep_last`` are kept.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

from dwamlib.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_state_strict,
    save_checkpoint,
)
from dwamlib.utils.io import atomic_write_text


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim/{idx}/{k}"] = v
            else:
                scalars[f"{idx}/{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict, meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("optim/"):
            _, idx, k = key.split("/", 2)
            state.setdefault(int(idx), {})[k] = v
    for key, v in meta.get("scalars", {}).items():
        idx, k = key.split("/", 1)
        state.setdefault(int(idx), {})[k] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def save_train_state(
    run: str | Path,
    step: int,
    modules: dict[str, torch.nn.Module],
    optimizer: torch.optim.Optimizer,
    meta: dict,
    keep_last: int = 3,
) -> Path:
    run = Path(run)
    folder = run / "checkpoints" / f"step_{step:07d}"
    tensors = {f"{name}/{k}": v for name, m in modules.items() for k, v in m.state_dict().items()}
    otensors, ometa = _flatten_optimizer(optimizer)
    tensors.update(otensors)
    tensors["rng/torch"] = torch.get_rng_state()
    save_checkpoint(
        folder, tensors, {**meta, "step": step, "optimizer": ometa, "modules": sorted(modules)}
    )
    atomic_write_text(run / "checkpoints" / "latest", folder.name + "\n")
    done = sorted(p for p in (run / "checkpoints").glob("step_*") if p.is_dir())
    for old in done[:-keep_last] if keep_last > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return folder


def latest_checkpoint(run: str | Path) -> Path | None:
    """The newest complete checkpoint of a run, or None."""
    ck = Path(run) / "checkpoints"
    pointer = ck / "latest"
    if pointer.exists():
        cand = ck / pointer.read_text().strip()
        if (cand / "meta.json").exists():
            return cand
    done = sorted(p for p in ck.glob("step_*") if (p / "meta.json").exists())
    return done[-1] if done else None


def load_train_state(
    folder: str | Path,
    modules: dict[str, torch.nn.Module],
    optimizer: torch.optim.Optimizer | None,
    expect: dict | None = None,
) -> dict:
    """Restore modules, optimiser and RNG from ``folder``; returns its metadata.

    ``expect`` maps metadata keys to the values this run needs (stage, model configuration,
    dataset fingerprint, ...); any difference raises ``CheckpointError`` naming the key.
    """
    tensors, meta = load_checkpoint(folder)
    for key, want in (expect or {}).items():
        have = meta.get(key)
        if json.dumps(have, sort_keys=True, default=str) != json.dumps(
            want, sort_keys=True, default=str
        ):
            raise CheckpointError(
                f"{folder}/meta.json does not match this run: {key} is "
                f"{have!r} in the checkpoint but {want!r} here"
            )
    for name, m in modules.items():
        load_state_strict(m, tensors, f"{name}/", f"{folder}/weights.safetensors")
    if optimizer is not None:
        optimizer.load_state_dict(_unflatten_optimizer(tensors, meta["optimizer"]))
    if "rng/torch" in tensors:
        torch.set_rng_state(tensors["rng/torch"])
    return meta
