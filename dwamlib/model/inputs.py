"""From observations (or dataset batches) to the model's inputs: one path for training and serving.

``ObservationEncoder`` is the one place where an observation becomes ``WAMInputs``: the current
head image and the history-flow renderings become the condition video and its frozen-VAE latents,
the instruction its text tokens, the state and the kinematic descriptors their normalised forms.
The policy's queries (``dwamlib.policy``) and the training batches (``dwamlib.train.data``) both
call it, so what a model is trained on is what it is served (a test feeds one episode window
through both and compares the tensors).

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

MIN_STD = 1e-4


@dataclass
class WAMInputs:
    """Conditioning of one query (tensors on the model's device).

    cond_latents (B, C, Fc, h, w); text (B, Lt, text_dim); text_mask (B, Lt) bool;
    state (B, S) normalised; features (B, K, 12) standardised; interval_valid and
    acceleration_valid (B, K) bool.
    """

    cond_latents: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    state: torch.Tensor
    features: torch.Tensor
    interval_valid: torch.Tensor
    acceleration_valid: torch.Tensor

    @property
    def batch(self) -> int:
        return self.cond_latents.shape[0]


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


class ObservationEncoder:
    """Observations -> ``WAMInputs`` with a policy's frozen VAE, text encoder, descriptor
    statistics and state normalisation.

    ``condition(current, flow_rgb, past_rgb)`` gives the condition latents (the expensive part:
    training caches them per window); ``inputs(cond, ...)`` adds the text tokens and the
    normalised state and descriptors; ``observation(...)`` does both for one query.
    """

    def __init__(self, cfg: ModelConfig, vae, text, descriptor_stats, state_norm: Normalizer):
        self.cfg, self.vae, self.text = cfg, vae, text
        self.descriptor_stats, self.state_norm = descriptor_stats, state_norm

    @torch.no_grad()
    def condition(
        self,
        current: np.ndarray,
        flow_rgb: np.ndarray | None,
        past_rgb: np.ndarray | None = None,
    ) -> torch.Tensor:
        """Condition latents (B, C, Fc, h, w) of ``condition_video`` (arguments as there)."""
        return self.vae.encode(condition_video(current, flow_rgb, self.cfg, past_rgb))

    @torch.no_grad()
    def frame_latent(self, image: np.ndarray) -> torch.Tensor:
        """One frame (H, W, 3) uint8 alone through the causal VAE: (1, C, 1, h, w), the first
        latent of ``future_video`` (the decoder's anchor for imagined frames)."""
        frames = _resize(np.asarray(image)[None], self.cfg.vae.image_size)[:, None]
        return self.vae.encode(_to_tensor(frames))

    def inputs(
        self,
        cond_latents: torch.Tensor,
        instructions: list[str],
        state: np.ndarray,
        features: np.ndarray,
        interval_valid: np.ndarray,
        acceleration_valid: np.ndarray,
        device="cpu",
    ) -> WAMInputs:
        """state (B, 8) in robot units; features (B, K, 12) raw descriptors with their masks
        (B, K); standardised and normalised here."""
        feats = self.descriptor_stats.standardise(features, interval_valid, acceleration_valid)
        text, mask = self.text.encode(list(instructions))

        def t(x, dtype=torch.float32):
            return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

        return WAMInputs(
            cond_latents.to(device),
            text.to(device),
            mask.to(device),
            t(self.state_norm.normalise(state)),
            t(feats),
            t(interval_valid, torch.bool),
            t(acceleration_valid, torch.bool),
        )

    def query_condition(self, image: np.ndarray, motion) -> torch.Tensor:
        """The condition latents (1, C, Fc, h, w) of one query: the head image (H, W, 3) uint8
        and a ``MotionObservation``."""
        past = None if motion.past_rgb is None else motion.past_rgb[None]
        return self.condition(image[None], motion.flow_rgb[None], past)

    def query_inputs(self, cond, state: np.ndarray, motion, instruction: str) -> WAMInputs:
        """``inputs`` of one query from its condition latents, state (8,), motion, instruction."""
        return self.inputs(
            cond,
            [instruction],
            np.asarray(state)[None],
            motion.features[None],
            motion.interval_valid[None],
            motion.acceleration_valid[None],
        )

    def observation(self, image: np.ndarray, state: np.ndarray, motion, instruction: str):
        """``WAMInputs`` (batch 1) of one query: the head image (H, W, 3) uint8, the state (8,),
        a ``MotionObservation`` and the instruction."""
        cond = self.query_condition(image, motion)
        return self.query_inputs(cond, state, motion, instruction)
