"""Training checkpoints: everything needed to continue a run exactly where it stopped.

A checkpoint folder ``<run>/checkpoints/step_<k>/`` holds ``weights.safetensors`` (every module's
parameters and buffers, the optimiser's tensors, the RNG state) and ``meta.json`` (the stage, the
step, the configurations, the optimiser's scalar settings, normalisation and descriptor
statistics, the dataset fingerprint, the loss history). Both are written atomically, the folder's
name is published in ``<run>/checkpoints/latest`` last, and only the newest ``keep_last`` are kept.
"""

from __future__ import annotations

import hashlib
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


def _short(v, n: int = 80) -> str:
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def _first_difference(have, want, path: str = "") -> str:
    """'' or ' (first difference: model.video_dim 192 vs 256)' for nested dicts."""
    if isinstance(have, dict) and isinstance(want, dict):
        for k in sorted(set(have) | set(want), key=str):
            if k not in have or k not in want:
                side = "run" if k in want else "checkpoint"
                return f" (first difference: {path}{k} only in the {side})"
            sub = _first_difference(have[k], want[k], f"{path}{k}.")
            if sub:
                return sub
        return ""
    same = json.dumps(have, sort_keys=True, default=str) == json.dumps(
        want, sort_keys=True, default=str
    )
    if same or not path:
        return ""
    return f" (first difference: {path.rstrip('.')} {_short(have, 40)} vs {_short(want, 40)})"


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


class CheckpointMismatch(CheckpointError):
    """An intact checkpoint of another run (other data, configuration, VAE, ...)."""


def state_digest(module: torch.nn.Module) -> str:
    """A short hash of a module's parameters and buffers (names, shapes, dtypes, values): the
    identity of a frozen input such as the VAE, stored with checkpoints and checked on resume."""

    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def checkpoints(run: str | Path) -> list[Path]:
    """The run's checkpoint folders that have their metadata, newest first."""
    ck = Path(run) / "checkpoints"
    return sorted((p for p in ck.glob("step_*") if (p / "meta.json").exists()), reverse=True)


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
            raise CheckpointMismatch(
                f"{folder}/meta.json does not match this run: {key} is "
                f"{_short(have)} in the checkpoint but {_short(want)} here"
                f"{_first_difference(have, want)}; resume with the run's own inputs, or train "
                "into a new --out"
            )
    for name, m in modules.items():
        load_state_strict(m, tensors, f"{name}/", f"{folder}/weights.safetensors")
    if optimizer is not None:
        optimizer.load_state_dict(_unflatten_optimizer(tensors, meta["optimizer"]))
    if "rng/torch" in tensors:
        torch.set_rng_state(tensors["rng/torch"])
    return meta
