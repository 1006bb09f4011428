"""From observations (or dataset batches) to the model's inputs: one path for training and serving.

``ObservationEncoder`` is the one place where an observation becomes ``WAMInputs``: the current
frame (the head view, or the multi-view composite of ``ModelConfig.views``) and the history-flow
renderings become the condition video and its frozen-VAE latents,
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
    acceleration_valid (B, K) bool; image (B, 3 (1 + K'), H, W) in [0, 1]: the current
    observation frame (``compose_views``) and the history frames the target estimator reads
    (``ObservationEncoder.frame_image``), only for a model with one (``ModelConfig.estimator``),
    else None.
    """

    cond_latents: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    state: torch.Tensor
    features: torch.Tensor
    interval_valid: torch.Tensor
    acceleration_valid: torch.Tensor
    image: torch.Tensor | None = None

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


def compose_views(views: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """The observation frame of ``cfg.views``: (..., V, H, W, 3) uint8 -> (..., H', W', 3).

    One view is resized to ``cfg.vae.image_size``. Several follow the release's multi-view
    composite: the head view on top at that size, the others below it side by side at half its
    height and width (the head exactly twice a tile's size), the row centred and black where no
    tile fills it. The frame is ``cfg.frame_size``.
    """
    views = np.asarray(views)
    if views.ndim < 4 or views.shape[-4] != len(cfg.views) or views.shape[-1] != 3:
        raise ValueError(
            f"views must be (..., V={len(cfg.views)}, H, W, 3) for {cfg.views}, got {views.shape}"
        )
    h, w = cfg.vae.image_size
    head = _resize(views[..., 0, :, :, :], (h, w))
    if len(cfg.views) == 1:
        return head
    th, tw = h // 2, w // 2
    out = np.zeros((*views.shape[:-4], h + th, w, 3), np.uint8)
    out[..., :h, :, :] = head
    n = len(cfg.views) - 1
    left = (w - n * tw) // 2
    for i in range(n):
        x0 = left + i * tw
        out[..., h:, x0 : x0 + tw, :] = _resize(views[..., 1 + i, :, :, :], (th, tw))
    return out


def _current_views(current: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """(B, V, H, W, 3) current views; a single-view model also takes (B, H, W, 3)."""
    current = np.asarray(current)
    if current.ndim == 4 and len(cfg.views) == 1:
        current = current[:, None]
    return current


def condition_video(
    current: np.ndarray,
    flow_rgb: np.ndarray | None,
    cfg: ModelConfig,
    past_rgb: np.ndarray | None = None,
) -> torch.Tensor:
    """The condition video (B, T, 3, H', W') in [0, 1] at ``cfg.frame_size``.

    current (B, V, H, W, 3) uint8, the current frames of ``cfg.views`` (a single-view model also
    takes (B, H, W, 3)), composed by ``compose_views``; flow_rgb (B, K, h, w, 3) uint8, the
    history-flow renderings of the head camera, resized to the frame (the release resizes them to
    the composite's size); past_rgb (B, K, H, W, 3) uint8, the head frames at the intervals'
    start points (only the ``rgb_history`` control reads them). T = pad + K + 1, where
    ``cfg.condition_pad`` black frames lead so that the VAE sees 1 + 4k frames; T = 1 for
    ``static``.
    """
    size = cfg.frame_size
    cur = compose_views(_current_views(current, cfg), cfg)[:, None]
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
    """[O_t, future frames] for the VAE (B, 1 + F, 3, H', W'); its latents after the first are
    the video target (the causal VAE encodes the first frame alone). current (B, V, H, W, 3),
    future (B, F, V, H, W, 3) uint8, both composed by ``compose_views`` (a single-view model also
    takes (B, H, W, 3) and (B, F, H, W, 3))."""
    future = np.asarray(future)
    if future.ndim == 5 and len(cfg.views) == 1:
        future = future[:, :, None]
    cur = compose_views(_current_views(current, cfg), cfg)[:, None]
    return _to_tensor(np.concatenate([cur, compose_views(future, cfg)], axis=1))


def check_cameras(images: dict, cameras) -> None:
    """Refuse a camera -> frame dict that lacks one of ``cameras`` (a policy's views), by name."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(
            f"the policy reads the cameras {list(cameras)}, missing {missing} (got {list(images)})"
        )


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

    def check_cameras(self, images: dict) -> None:
        """Refuse a camera -> frame dict that lacks a view of the layout, by name."""
        check_cameras(images, self.cfg.views)

    def views(self, images) -> np.ndarray:
        """The current frames of ``cfg.views`` from a camera -> (H, W, 3) dict: (1, V, H, W, 3).
        A single-view model also takes the head frame (H, W, 3) itself."""
        if not isinstance(images, dict):
            if len(self.cfg.views) > 1:
                raise TypeError(
                    f"the layout {list(self.cfg.views)} needs a camera -> frame dict, got one array"
                )
            return np.asarray(images)[None, None]
        self.check_cameras(images)
        sizes = {np.shape(images[c]) for c in self.cfg.views}
        if len(sizes) > 1:
            raise ValueError(f"the views {list(self.cfg.views)} differ in size: {sorted(sizes)}")
        return np.stack([np.asarray(images[c]) for c in self.cfg.views])[None]

    def frame_image(
        self,
        views: np.ndarray,
        past_rgb: np.ndarray | None = None,
        flow_rgb: np.ndarray | None = None,
    ) -> torch.Tensor:
        """The observation frame of (B, V, H, W, 3) uint8 current views (a single-view model also
        takes (B, H, W, 3)) as the target estimator reads it: (B, 3, H', W') in [0, 1]. K history
        frames follow along channels where the estimator reads them
        (``ModelConfig.estimator_history``): the K past head frames ``past_rgb`` (B, K, H, W, 3)
        uint8 (the history's interval starts, ``MotionObservation.past_rgb``) or the K history-
        flow renderings ``flow_rgb`` (B, K, h, w, 3) uint8, resized to the frame:
        (B, 3 (1 + K), H', W')."""
        cfg = self.cfg
        frame = compose_views(_current_views(views, cfg), cfg)
        parts = [_to_tensor(frame[:, None])[:, 0]]
        kind = cfg.estimator_history
        if kind != "none":
            k = cfg.history_count
            src, name = (past_rgb, "past_rgb") if kind == "rgb" else (flow_rgb, "flow_rgb")
            if src is None or np.ndim(src) != 5 or np.shape(src)[1] != k:
                got = None if src is None else np.shape(src)
                what = (
                    "the K past head frames (MotionHistory(keep_rgb=True))"
                    if kind == "rgb"
                    else "the K history-flow renderings (MotionObservation.flow_rgb)"
                )
                raise ValueError(
                    f"the target estimator reads {what}: {name} must be (B, K={k}, H, W, 3) "
                    f"uint8, got {got}"
                )
            hist = _to_tensor(_resize(np.asarray(src), cfg.frame_size))
            parts.append(hist.flatten(1, 2))  # (B, K, 3, H', W') -> (B, 3 K, H', W')
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    @torch.no_grad()
    def frame_latent(self, images) -> torch.Tensor:
        """The current frame alone through the causal VAE: (1, C, 1, h, w), the first latent of
        ``future_video`` (the decoder's anchor for imagined frames)."""
        frames = compose_views(self.views(images), self.cfg)[:, None]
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
        image: torch.Tensor | None = None,
    ) -> WAMInputs:
        """state (B, 8) in robot units; features (B, K, 12) raw descriptors with their masks
        (B, K); standardised and normalised here; ``image`` the observation frames
        (``frame_image``), needed where the model has a target estimator."""
        if self.cfg.estimator is not None and image is None:
            raise ValueError(
                "the model's target estimator reads the current frame's pixels "
                "(ModelConfig.estimator): pass image= (ObservationEncoder.frame_image)"
            )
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
            None if image is None else image.to(device),
        )

    def query_condition(self, images, motion) -> torch.Tensor:
        """The condition latents (1, C, Fc, h, w) of one query: the current frames (camera ->
        (H, W, 3) uint8, at least ``cfg.views``; see ``views``) and a ``MotionObservation``."""
        past = None if motion.past_rgb is None else motion.past_rgb[None]
        return self.condition(self.views(images), motion.flow_rgb[None], past)

    def query_inputs(
        self, cond, state: np.ndarray, motion, instruction: str, images=None
    ) -> WAMInputs:
        """``inputs`` of one query from its condition latents, state (8,), motion, instruction;
        the current frames (``images``) are read only by a target estimator."""
        image = None
        if self.cfg.estimator is not None:
            if images is None:
                raise ValueError("the model's target estimator needs the current frames: images=")
            past = None if motion.past_rgb is None else motion.past_rgb[None]
            image = self.frame_image(self.views(images), past, motion.flow_rgb[None])
        return self.inputs(
            cond,
            [instruction],
            np.asarray(state)[None],
            motion.features[None],
            motion.interval_valid[None],
            motion.acceleration_valid[None],
            image=image,
        )

    def observation(self, images, state: np.ndarray, motion, instruction: str):
        """``WAMInputs`` (batch 1) of one query: the current frames (see ``views``), the state
        (8,), a ``MotionObservation`` and the instruction."""
        cond = self.query_condition(images, motion)
        return self.query_inputs(cond, state, motion, instruction, images)
