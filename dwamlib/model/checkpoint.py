"""Checkpoints: safetensors weights + JSON metadata, loaded without pickle.

A checkpoint is a folder with ``weights.safetensors`` and ``meta.json``; the metadata records the
SHA-256 of the weights file, so a truncated or altered file is detected and named.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from dwamlib.utils.io import atomic_write_bytes, atomic_write_json

WEIGHTS, META = "weights.safetensors", "meta.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged or does not match what loads it."""


def save_checkpoint(
    folder: str | os.PathLike, tensors: dict[str, torch.Tensor], meta: dict
) -> Path:
    """Write weights and metadata atomically (weights first, metadata naming their hash last)."""
    folder = Path(folder)
    data = st_save({k: v.detach().contiguous().cpu() for k, v in tensors.items()})
    atomic_write_bytes(folder / WEIGHTS, data)
    atomic_write_json(folder / META, {**meta, "weights_sha256": hashlib.sha256(data).hexdigest()})
    return folder


def convert_checkpoint(
    src: str | os.PathLike, dst: str | os.PathLike, dtype: torch.dtype = torch.float16
) -> Path:
    """Copy a checkpoint folder with its floating-point tensors stored as ``dtype`` (modules
    cast them back when loading: ``load_state_dict`` copies into float32 parameters)."""
    tensors, meta = load_checkpoint(src)
    meta.pop("weights_sha256", None)
    conv = {k: v.to(dtype) if v.is_floating_point() else v for k, v in tensors.items()}
    return save_checkpoint(dst, conv, {**meta, "stored_dtype": str(dtype).replace("torch.", "")})


def load_checkpoint(folder: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    folder = Path(folder)
    wpath, mpath = folder / WEIGHTS, folder / META
    for p in (wpath, mpath):
        if not p.exists():
            raise FileNotFoundError(f"checkpoint file missing: {p}")
    try:
        meta = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{mpath} is not valid JSON: {e}") from None
    data = wpath.read_bytes()
    want = meta.get("weights_sha256")
    if want and hashlib.sha256(data).hexdigest() != want:
        raise CheckpointError(f"{wpath} is damaged: its SHA-256 does not match {mpath}")
    try:
        tensors = st_load(data)
    except Exception as e:
        raise CheckpointError(f"{wpath} is not a readable safetensors file: {e}") from None
    return tensors, meta


def load_state_strict(
    module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str, source: str
) -> None:
    """Load ``prefix``-ed tensors into ``module``, naming every mismatch."""
    own = module.state_dict()
    sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(sub))
    unexpected = sorted(set(sub) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(sub[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(sub)
        if sub[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(
            f"{source} does not fit the model ({prefix or 'root'}): " + ", ".join(parts)
        )
    module.load_state_dict(sub, strict=True)
