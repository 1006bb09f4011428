"""Masked optical flow, the history-flow rendering rho and per-interval displacement statistics.

Paper appendix "Motion Representation Construction" (the paper's Section 3.2):

- frames are resized to 64x64 with area interpolation and converted to grayscale;
- OpenCV Farneback gives the forward flow U (start -> end) and the backward flow V;
- pixel p is reliable when p + U(p) lies inside the frame and
  ``|U(p) + V(p + U(p))|^2 <= 0.01 (|U(p)|^2 + |V(p + U(p))|^2) + 0.5`` (V sampled bilinearly);
  with fewer than 10 % reliable pixels the whole interval is invalid;
- rho maps direction to hue (OpenCV HSV: hue = degrees / 2) and magnitude to value,
  ``value = 255 min(|U| / q, 1)`` with q the 99th-percentile magnitude. Dividing by q makes
  rho(aU) = rho(U) for a > 0: the picture keeps *where* and *which way*, not *how fast*.

All functions use numpy and OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dwamlib.motion.config import MotionConfig

_DEFAULT = MotionConfig()


@dataclass(frozen=True)
class MaskedFlow:
    """Forward flow of one interval after the forward-backward check.

    Attributes:
        flow: (h, w, 2) float32 displacement (dx, dy) in flow-grid pixels; rejected pixels are
            zero, and the whole field is zero when the interval fails the quality threshold.
        valid: (h, w) bool, the pixels that passed the check (all False for an invalid interval).
        reliable_fraction: fraction of pixels that passed the check (measured even when the
            interval is then declared invalid).
        quality_valid: False when ``reliable_fraction < min_reliable_fraction``.
    """

    flow: np.ndarray
    valid: np.ndarray
    reliable_fraction: float
    quality_valid: bool

    @classmethod
    def invalid(cls, size: tuple[int, int]) -> MaskedFlow:
        """The representation of an interval that has no flow (e.g. before the episode)."""
        h, w = size
        return cls(np.zeros((h, w, 2), np.float32), np.zeros((h, w), bool), 0.0, False)

    def scaled(self, a: float) -> MaskedFlow:
        """The same field with every displacement multiplied by ``a`` (for invariance checks)."""
        return MaskedFlow(
            (self.flow * np.float32(a)).astype(np.float32),
            self.valid,
            self.reliable_fraction,
            self.quality_valid,
        )


def check_rgb(image: object, name: str = "image") -> np.ndarray:
    """Validate an HWC uint8 RGB image and return it as a contiguous array."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3), got {image.shape}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"{name} is too small: {image.shape}")
    return np.ascontiguousarray(image)


def to_flow_gray(image: np.ndarray, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """Resize an RGB frame to the flow grid with area interpolation and convert to grayscale."""
    image = check_rgb(image)
    h, w = cfg.compute_size
    if image.shape[:2] != (h, w):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def farneback(gray0: np.ndarray, gray1: np.ndarray, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """Dense Farneback flow from ``gray0`` to ``gray1``: (h, w, 2) float32."""
    return cv2.calcOpticalFlowFarneback(gray0, gray1, None, **cfg.farneback_kwargs())


def forward_backward_mask(
    forward: np.ndarray, backward: np.ndarray, cfg: MotionConfig = _DEFAULT
) -> np.ndarray:
    """The per-pixel reliability mask of the forward-backward consistency check.

    Args:
        forward: (h, w, 2) flow U from the start frame to the end frame.
        backward: (h, w, 2) flow V from the end frame to the start frame.

    Returns:
        (h, w) bool: p + U(p) lies inside the frame (pixel centres 0..w-1, 0..h-1) and the cycle
        error passes ``|U + V'|^2 <= rel (|U|^2 + |V'|^2) + abs`` with V' = V(p + U(p)) sampled
        bilinearly.
    """
    h, w = forward.shape[:2]
    if forward.shape != (h, w, 2) or backward.shape != (h, w, 2):
        raise ValueError(f"flows must both be (h, w, 2), got {forward.shape} and {backward.shape}")
    forward = forward.astype(np.float32, copy=False)
    backward = backward.astype(np.float32, copy=False)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x = xs + forward[..., 0]
    map_y = ys + forward[..., 1]
    inside = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
    inside &= np.isfinite(map_x) & np.isfinite(map_y)
    warped = cv2.remap(
        backward,
        np.nan_to_num(map_x),
        np.nan_to_num(map_y),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    cycle = np.sum((forward + warped) ** 2, axis=-1)
    bound = cfg.fb_relative_error * (np.sum(forward**2, axis=-1) + np.sum(warped**2, axis=-1))
    return inside & (cycle <= bound + cfg.fb_absolute_error)


def masked_flow_from_fields(
    forward: np.ndarray, backward: np.ndarray, cfg: MotionConfig = _DEFAULT
) -> MaskedFlow:
    """Apply the forward-backward check and the quality threshold to given flow fields."""
    reliable = forward_backward_mask(forward, backward, cfg)
    fraction = float(reliable.mean())
    quality = fraction >= cfg.min_reliable_fraction and reliable.any()
    if not quality:
        return MaskedFlow(
            np.zeros(forward.shape, np.float32), np.zeros(reliable.shape, bool), fraction, False
        )
    flow = np.where(reliable[..., None], forward, 0.0).astype(np.float32)
    return MaskedFlow(flow, reliable, fraction, True)


def masked_flow_gray(
    gray0: np.ndarray, gray1: np.ndarray, cfg: MotionConfig = _DEFAULT
) -> MaskedFlow:
    """``masked_flow`` on frames already on the flow grid (see ``to_flow_gray``)."""
    return masked_flow_from_fields(farneback(gray0, gray1, cfg), farneback(gray1, gray0, cfg), cfg)


def masked_flow(
    prev_rgb: np.ndarray, next_rgb: np.ndarray, cfg: MotionConfig = _DEFAULT
) -> MaskedFlow:
    """Forward flow from ``prev_rgb`` to ``next_rgb`` with unreliable pixels removed.

    Args:
        prev_rgb, next_rgb: (H, W, 3) uint8 RGB frames of the same shape, any size; they are
            resized to ``cfg.compute_size`` with area interpolation.
    """
    prev_rgb = check_rgb(prev_rgb, "prev_rgb")
    next_rgb = check_rgb(next_rgb, "next_rgb")
    if prev_rgb.shape != next_rgb.shape:
        raise ValueError(f"prev_rgb {prev_rgb.shape} and next_rgb {next_rgb.shape} differ in shape")
    return masked_flow_gray(to_flow_gray(prev_rgb, cfg), to_flow_gray(next_rgb, cfg), cfg)


def _statistic_pixels(masked: MaskedFlow, cfg: MotionConfig) -> np.ndarray | None:
    """The (N, 2) displacements that statistics are computed over, or None if there are none."""
    if not masked.quality_valid or not masked.valid.any():
        return None
    if cfg.statistics_over == "valid":
        return masked.flow[masked.valid]
    return masked.flow.reshape(-1, 2)  # "field": rejected pixels count as zeros


def render_scale(masked: MaskedFlow, cfg: MotionConfig = _DEFAULT) -> float:
    """The normaliser q of the rendering: a magnitude percentile, or ``cfg.render_scale``."""
    if cfg.render_scale is not None:
        return float(cfg.render_scale)
    d = _statistic_pixels(masked, cfg)
    if d is None:
        return 0.0
    return float(np.percentile(np.linalg.norm(d, axis=-1), cfg.percentile))


def render_flow(masked: MaskedFlow, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """The rendering rho of a masked field: (h, w, 3) uint8 RGB.

    Hue is the flow direction in OpenCV's HSV convention (degrees / 2, 0..179), saturation 255,
    value ``255 min(|U| / q, 1)``; rejected pixels are black, and the whole map is black when
    q < 1e-6 or the interval is invalid. Hue and value are rounded to the nearest level; with
    ``statistics_over="field"`` (the authors' release) they are truncated as the release does
    (``astype(uint8)``), so that mode renders the release's frames bit for bit.
    """
    h, w = masked.flow.shape[:2]
    out = np.zeros((h, w, 3), np.uint8)
    q = render_scale(masked, cfg)
    if not masked.quality_valid or not np.isfinite(q) or q < 1e-6:
        return out
    fx = np.ascontiguousarray(masked.flow[..., 0])
    fy = np.ascontiguousarray(masked.flow[..., 1])
    mag, ang = cv2.cartToPolar(fx, fy, angleInDegrees=True)
    hsv = np.empty((h, w, 3), np.uint8)
    to_level = np.floor if cfg.statistics_over == "field" else np.round  # release: truncation
    hsv[..., 0] = to_level(ang / 2.0).astype(np.int32) % 180
    hsv[..., 1] = 255
    hsv[..., 2] = to_level(255.0 * np.clip(mag / q, 0.0, 1.0)).astype(np.uint8)
    hsv[~masked.valid] = 0
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def interval_statistics(masked: MaskedFlow, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """Displacement statistics of one interval: (4,) float32.

    ``[mean dx, mean dy, mean |d|, p99 |d|]`` in flow-grid pixels, over the reliable pixels
    (``statistics_over="valid"``, the paper) or the whole filtered field (``"field"``). An
    invalid interval gives zeros.
    """
    d = _statistic_pixels(masked, cfg)
    if d is None:
        return np.zeros(4, np.float32)
    mag = np.linalg.norm(d, axis=-1)
    stats = [
        d[:, 0].mean(),
        d[:, 1].mean(),
        mag.mean(),
        np.percentile(mag, cfg.descriptor_percentile),
    ]
    return np.asarray(stats, np.float32)
