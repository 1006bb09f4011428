"""Pictures of the motion representation: flow renderings, reliability masks, descriptors."""

from __future__ import annotations

import cv2
import matplotlib.pyplot as plt
import numpy as np

from dwamlib.motion.config import MotionConfig
from dwamlib.motion.descriptors import DESCRIPTOR_NAMES, DESCRIPTOR_UNITS
from dwamlib.motion.flow import MaskedFlow, render_flow
from dwamlib.motion.history import MotionObservation


def color_wheel(size: int = 64) -> np.ndarray:
    """The rendering's colour legend: hue = direction, value = magnitude / q. (size, size, 3)."""
    c = (size - 1) / 2
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    u, v = (xs - c) / c, (ys - c) / c
    inside = u**2 + v**2 <= 1.0
    flow = np.stack([u, v], -1) * inside[..., None]
    m = MaskedFlow(flow.astype(np.float32), inside, float(inside.mean()), True)
    return render_flow(m, MotionConfig(render_scale=1.0))


def quiver(
    ax, flow: np.ndarray, valid: np.ndarray | None = None, step: int = 4, color: str = "yellow"
) -> None:
    """Draw every ``step``-th flow vector of an (h, w, 2) field on ``ax``."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    f = flow[ys, xs]
    keep = np.ones(xs.shape, bool) if valid is None else valid[ys, xs]
    ax.quiver(
        xs[keep],
        ys[keep],
        f[..., 0][keep],
        f[..., 1][keep],
        color=color,
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.006,
    )


def plot_masked_flow(
    frame0: np.ndarray,
    frame1: np.ndarray,
    masked: MaskedFlow,
    cfg: MotionConfig | None = None,
    title: str | None = None,
):
    """Start frame, end frame, forward flow arrows, reliability mask and the rendering rho."""
    cfg = cfg or MotionConfig()
    h, w = cfg.compute_size
    small0 = cv2.resize(frame0, (w, h), interpolation=cv2.INTER_AREA)
    fig, axes = plt.subplots(1, 5, figsize=(14, 3))
    axes[0].imshow(frame0)
    axes[0].set_title("start frame")
    axes[1].imshow(frame1)
    axes[1].set_title("end frame")
    axes[2].imshow(small0)
    quiver(axes[2], masked.flow, masked.valid)
    axes[2].set_title("forward flow (reliable)")
    axes[3].imshow(masked.valid, cmap="gray", vmin=0, vmax=1)
    axes[3].set_title(f"reliable {masked.reliable_fraction:.0%}")
    axes[4].imshow(render_flow(masked, cfg))
    axes[4].set_title("rendering rho")
    for ax in axes:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_flow_history(
    obs: MotionObservation, current: np.ndarray | None = None, title: str | None = None, axes=None
):
    """The K history renderings R_1..R_K (oldest first), and the current frame if given."""
    k = obs.flow_rgb.shape[0]
    n = k + (current is not None)
    if axes is None:
        fig, axes = plt.subplots(1, n, figsize=(2.4 * n, 2.6))
    else:
        fig = axes[0].figure
    for i in range(k):
        axes[i].imshow(obs.flow_rgb[i])
        s, e = obs.intervals[i]
        tag = "" if obs.interval_valid[i] else " (invalid)"
        axes[i].set_title(f"R_{i + 1}: [{s}, {e}]{tag}", fontsize=9)
        axes[i].axis("off")
    if current is not None:
        axes[k].imshow(current)
        axes[k].set_title("current O_t", fontsize=9)
        axes[k].axis("off")
    if title:
        fig.suptitle(title)
    return fig


def plot_descriptors(
    features: np.ndarray,
    interval_valid: np.ndarray,
    acceleration_valid: np.ndarray,
    title: str | None = None,
):
    """A table-like heat map of the (K, 12) descriptors; masked entries hatched grey."""
    k = features.shape[0]
    fig, ax = plt.subplots(figsize=(11, 0.6 * k + 1.4))
    shown = np.ma.masked_array(features, mask=np.zeros_like(features, bool))
    shown.mask[~interval_valid] = True
    shown.mask[~acceleration_valid, 9:] = True
    scale = np.maximum(np.abs(features).max(axis=0, keepdims=True), 1e-9)
    ax.imshow(shown / scale, cmap="coolwarm", vmin=-1, vmax=1, aspect="auto")
    for i in range(k):
        for j in range(12):
            txt = "--" if shown.mask[i, j] else f"{features[i, j]:.3g}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=8)
    ax.set_xticks(range(12))
    ax.set_xticklabels(
        [f"{n}\n[{u}]" for n, u in zip(DESCRIPTOR_NAMES, DESCRIPTOR_UNITS, strict=True)], fontsize=7
    )
    ax.set_yticks(range(k))
    ax.set_yticklabels([f"interval {i + 1}" for i in range(k)])
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig
