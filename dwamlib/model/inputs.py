"""From observations (or dataset batches) to the model's inputs.

The condition video is ``[R_1, ..., R_K, O_t]`` along time (paper "History-Flow Conditioning"):
the K history-flow renderings and the current head image, encoded by the frozen VAE. Variants:
``static`` encodes ``[O_t]`` alone; ``kinematic_only`` replaces the renderings by black frames
with the same geometry (paper "w/o flow"); the ``rgb_history`` control puts the past head frames
there instead. Where K + 1 is not 1 + 4k, black frames lead (``ModelConfig.condition_pad``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from dwamlib.model.config import ModelConfig
from dwamlib.model.dynamicwam import WAMInputs

MIN_STD = 1e-4


@dataclass
class Normalizer:
    """Per-dimension mean/std of states or actions (fitted on the training split)."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self):
        mean, std = np.asarray(self.mean, np.float64), np.asarray(self.std, np.float64)
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(f"Normalizer: mean {mean.shape} and std {std.shape} must be (D,)")
        if not (np.isfinite(mean).all() and np.isfinite(std).all()) or (std < 0).any():
            raise ValueError(
                f"Normalizer: mean and std must be finite and std >= 0 (mean {mean.tolist()}, "
                f"std {std.tolist()}); the data it was fitted on holds NaN or inf"
            )
        self.mean = mean.astype(np.float32)
        # a dimension that (almost) never varied in the data is centred but not scaled: dividing
        # by a tiny std would turn any deviation at run time into a huge input
        self.std = np.where(std < MIN_STD, 1.0, std).astype(np.float32)

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        return cls(x.mean(0), x.std(0))

    @classmethod
    def identity(cls, dim: int) -> Normalizer:
        return cls(np.zeros(dim), np.ones(dim))

    def normalise(self, x):
        return (np.asarray(x, np.float32) - self.mean) / self.std

    def denormalise(self, x):
        return np.asarray(x, np.float32) * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"]), np.asarray(d["std"]))


def _resize(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if frames.shape[-3:-1] == tuple(size):
        return frames
    flat = frames.reshape(-1, *frames.shape[-3:])
    out = np.stack([cv2.resize(f, (size[1], size[0]), interpolation=cv2.INTER_AREA) for f in flat])
    return out.reshape(*frames.shape[:-3], size[0], size[1], 3)


def condition_video(
    current: np.ndarray,
    flow_rgb: np.ndarray | None,
    cfg: ModelConfig,
    past_rgb: np.ndarray | None = None,
) -> torch.Tensor:
    """The condition video (B, T, 3, H', W') in [0, 1] at the VAE's image size.

    current (B, H, W, 3) uint8; flow_rgb (B, K, h, w, 3) uint8, the history-flow renderings;
    past_rgb (B, K, H, W, 3) uint8, the head frames at the intervals' start points (only the
    ``rgb_history`` control reads them). T = pad + K + 1, where ``cfg.condition_pad`` black frames
    lead so that the VAE sees 1 + 4k frames; T = 1 for ``static``.
    """
    size = cfg.vae.image_size
    cur = _resize(np.asarray(current), size)[:, None]
    kind = cfg.history_kind
    if kind == "none":
        return _to_tensor(cur)
    src = past_rgb if kind == "rgb" else flow_rgb
    if src is None:
        what = "past_rgb (the past head frames)" if kind == "rgb" else "flow_rgb"
        raise ValueError(f"the {cfg.variant} variant needs {what}")
    src = np.asarray(src)
    if src.ndim != 5 or src.shape[1] != cfg.history_count:
        raise ValueError(
            f"history frames must be (B, K={cfg.history_count}, H, W, 3), got {src.shape}"
        )
    hist = _resize(src, size)
    if kind == "black":
        hist = np.zeros_like(hist)
    pad = np.zeros((len(hist), cfg.condition_pad, *hist.shape[2:]), np.uint8)
    return _to_tensor(np.concatenate([pad, hist, cur], axis=1))


def _to_tensor(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 1, 4, 2, 3).float() / 255.0


def future_video(current: np.ndarray, future: np.ndarray, cfg: ModelConfig) -> torch.Tensor:
    """[O_t, future frames] for the VAE (B, 1 + F, 3, H, W); its latents after the first are the
    video target (the causal VAE encodes the first frame alone)."""
    size = cfg.vae.image_size
    frames = np.concatenate(
        [_resize(np.asarray(current), size)[:, None], _resize(np.asarray(future), size)], axis=1
    )
    return _to_tensor(frames)


def make_inputs(
    cond_latents: torch.Tensor,
    text: torch.Tensor,
    text_mask: torch.Tensor,
    state: np.ndarray,
    features_std: np.ndarray,
    interval_valid: np.ndarray,
    acceleration_valid: np.ndarray,
    device="cpu",
) -> WAMInputs:
    def t(x, dtype=torch.float32):
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

    return WAMInputs(
        cond_latents.to(device),
        text.to(device),
        text_mask.to(device),
        t(state),
        t(features_std),
        t(interval_valid, torch.bool),
        t(acceleration_valid, torch.bool),
    )
