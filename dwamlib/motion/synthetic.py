"""Synthetic textured scenes with known motion, for tests, benchmarks and notebooks 01-02.

A textured object (a square patch of smooth random texture) translates over a static textured
background by known, possibly sub-pixel, displacements. Sub-pixel positions are rendered with
bilinear warping, so the ground-truth displacement of every object pixel is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def smooth_texture(
    height: int, width: int, rng: np.random.Generator, sigma: float = 1.5
) -> np.ndarray:
    """Random colour texture blurred with a Gaussian of ``sigma`` px: (H, W, 3) uint8."""
    noise = rng.uniform(0, 255, size=(height, width, 3)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), sigma)
    lo, hi = np.percentile(blurred, [1, 99])
    return np.clip((blurred - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SyntheticSequence:
    """Frames of a translating textured object.

    Attributes:
        frames: (T, H, W, 3) uint8.
        positions: (T, 2) float top-left corner (x, y) of the object in each frame.
        masks: (T, H, W) bool, pixels covered by the object in each frame (fully, > 0.99).
        timestamps: (T,) seconds.
    """

    frames: np.ndarray
    positions: np.ndarray
    masks: np.ndarray
    timestamps: np.ndarray

    def displacement(self, i: int, j: int) -> np.ndarray:
        """True displacement (dx, dy) of the object from frame i to frame j."""
        return self.positions[j] - self.positions[i]


def _place(image: np.ndarray, x: float, y: float, height: int, width: int) -> np.ndarray:
    """Translate ``image`` (placed at the origin) to the sub-pixel position (x, y)."""
    m = np.float32([[1, 0, x], [0, 1, y]])
    return cv2.warpAffine(
        image,
        m,
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def translating_object(
    positions: np.ndarray,
    *,
    size: tuple[int, int] = (64, 64),
    object_size: int = 20,
    seed: int = 0,
    timestamps: np.ndarray | None = None,
    static_background: bool = True,
) -> SyntheticSequence:
    """Render a textured square at the given (x, y) positions over a textured background.

    Args:
        positions: (T, 2) top-left corners in pixels (floats allowed).
        size: (height, width) of the frames.
        object_size: side of the square object in pixels.
        seed: texture seed (the same seed gives the same textures).
        timestamps: (T,) seconds; default 0.05 s apart (20 Hz).
        static_background: False gives the background its own independent texture per frame
            (useful to make an interval fail the forward-backward check).
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (T, 2), got {positions.shape}")
    h, w = size
    rng = np.random.default_rng(seed)
    background = smooth_texture(h, w, rng)
    obj = smooth_texture(object_size, object_size, rng, sigma=1.2)
    obj_canvas = np.zeros((h, w, 3), np.uint8)
    obj_canvas[:object_size, :object_size] = obj
    mask_canvas = np.zeros((h, w), np.float32)
    mask_canvas[:object_size, :object_size] = 1.0
    frames, masks = [], []
    for x, y in positions:
        bg = background if static_background else smooth_texture(h, w, rng)
        o = _place(obj_canvas, x, y, h, w).astype(np.float32)
        m = _place(mask_canvas, x, y, h, w)
        frame = bg.astype(np.float32) * (1 - m[..., None]) + o * m[..., None]
        frames.append(np.clip(np.round(frame), 0, 255).astype(np.uint8))
        masks.append(m > 0.99)
    if timestamps is None:
        timestamps = 0.05 * np.arange(len(positions))
    return SyntheticSequence(
        np.stack(frames), positions, np.stack(masks), np.asarray(timestamps, np.float64)
    )


def constant_velocity(
    num_frames: int,
    velocity: tuple[float, float],
    *,
    start: tuple[float, float] = (10.0, 22.0),
    **kwargs,
) -> SyntheticSequence:
    """An object moving ``velocity`` = (vx, vy) pixels per frame from ``start``."""
    steps = np.arange(num_frames)[:, None]
    positions = np.asarray(start, np.float64)[None] + steps * np.asarray(velocity, np.float64)[None]
    return translating_object(positions, **kwargs)
