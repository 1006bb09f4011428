"""Checkpoints: safetensors weights + JSON metadata, loaded without pickle.

A checkpoint is a folder with ``weights.safetensors`` and ``meta.json``. The metadata records the
SHA-256 of the weights file (``weights_sha256``) and of itself (``meta_sha256``: the canonical JSON
of every other field, the weights hash included), so a truncated or altered weights file and an
edited ``meta.json`` (variant, normalisers, camera) are both detected and named. Both hashes are
required: a checkpoint that cannot be verified is refused. ``checkpoint_id`` is the identity of a
checkpoint (both hashes together), by which evaluation results are reused.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from dwamlib.utils.io import atomic_write_bytes, atomic_write_json

WEIGHTS, META = "weights.safetensors", "meta.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged or does not match what loads it."""


# where a save keeps the checkpoint it replaces until both new files are written: a save cut
# between the weights and the metadata leaves the old pair there, and ``load_checkpoint`` loads it
PREVIOUS = ".previous"


def save_checkpoint(
    folder: str | os.PathLike, tensors: dict[str, torch.Tensor], meta: dict
) -> Path:
    """Write weights and metadata, the pair atomically: each file is written atomically
    (weights first, metadata naming their hash last), and a checkpoint already in ``folder`` is
    kept (hard links in ``folder/.previous``) until both are, so a save killed between them
    leaves the old checkpoint loadable, never neither."""
    folder = Path(folder)
    data = st_save({k: v.detach().contiguous().cpu() for k, v in tensors.items()})
    meta = {k: v for k, v in meta.items() if k not in ("weights_sha256", "meta_sha256")}
    meta["weights_sha256"] = hashlib.sha256(data).hexdigest()
    prev = folder / PREVIOUS
    if _verifies(folder):  # the checkpoint this save replaces: kept until the new pair is whole
        shutil.rmtree(prev, ignore_errors=True)
        prev.mkdir(parents=True)
        for name in (WEIGHTS, META):
            try:
                os.link(folder / name, prev / name)
            except OSError:  # a file system without hard links
                shutil.copy2(folder / name, prev / name)
    atomic_write_bytes(folder / WEIGHTS, data)
    atomic_write_json(folder / META, sign_meta(meta))
    shutil.rmtree(prev, ignore_errors=True)
    return folder


def _verifies(folder: Path) -> bool:
    try:
        _load_verified(folder)
    except (CheckpointError, FileNotFoundError, OSError):
        return False
    return True


def _canonical(meta: dict) -> bytes:
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def sign_meta(meta: dict) -> dict:
    """``meta`` with its ``meta_sha256`` (over every other field, ``weights_sha256`` included)."""
    return {**meta, "meta_sha256": hashlib.sha256(_canonical(meta)).hexdigest()}


def checkpoint_id(folder: str | os.PathLike) -> str:
    """A checkpoint's identity: the hash of its weights' and its metadata's hashes (read from
    ``meta.json``; ``load_checkpoint`` verifies them)."""
    meta = json.loads((Path(folder) / META).read_text())
    both = f"{meta.get('weights_sha256')}:{meta.get('meta_sha256')}"
    return hashlib.sha256(both.encode()).hexdigest()[:16]


def convert_checkpoint(
    src: str | os.PathLike, dst: str | os.PathLike, dtype: torch.dtype = torch.float16
) -> Path:
    """Copy a checkpoint folder with its floating-point tensors stored as ``dtype`` (modules
    cast them back when loading: ``load_state_dict`` copies into float32 parameters)."""
    tensors, meta = load_checkpoint(src)
    meta.pop("weights_sha256", None)
    meta.pop("meta_sha256", None)
    conv = {k: v.to(dtype) if v.is_floating_point() else v for k, v in tensors.items()}
    return save_checkpoint(dst, conv, {**meta, "stored_dtype": str(dtype).replace("torch.", "")})


def load_checkpoint(folder: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """The verified (tensors, metadata) of a checkpoint folder. Where a save into it was cut
    short (``save_checkpoint``) the checkpoint it was replacing is loaded."""
    folder = Path(folder)
    try:
        return _load_verified(folder)
    except (CheckpointError, FileNotFoundError):
        if (folder / PREVIOUS / META).exists() and _verifies(folder / PREVIOUS):
            return _load_verified(folder / PREVIOUS)
        raise


def _load_verified(folder: Path) -> tuple[dict[str, torch.Tensor], dict]:
    wpath, mpath = folder / WEIGHTS, folder / META
    for p in (wpath, mpath):
        if not p.exists():
            raise FileNotFoundError(f"checkpoint file missing: {p}")
    try:
        meta = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{mpath} is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{mpath} is not a checkpoint's metadata (a JSON object)")
    for key in ("weights_sha256", "meta_sha256"):
        if not meta.get(key):
            raise CheckpointError(
                f"{mpath} has no {key}: the checkpoint cannot be verified and is refused; "
                "re-save it with dwamlib (dwamlib.model.checkpoint.save_checkpoint) from a "
                "trusted copy"
            )
    if hashlib.sha256(_canonical(meta)).hexdigest() != meta["meta_sha256"]:
        raise CheckpointError(
            f"{mpath} was changed after it was written (its meta_sha256 does not match its "
            "content): a checkpoint's variant, normalisers and camera are part of it"
        )
    data = wpath.read_bytes()
    if hashlib.sha256(data).hexdigest() != meta["weights_sha256"]:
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
