"""``python -m dwamlib demo``: the motion demo (the main job until the end-to-end pipeline lands).

Two synthetic episodes in which a textured object moves the same way at two speeds. It computes
the history flow and kinematic descriptors at one chunk boundary of each, shows that the
renderings agree (scale invariance) while the descriptors differ by the speed ratio, and writes a
figure and a JSON summary.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dwamlib.motion import MotionConfig, masked_flow, motion_observation, render_flow
from dwamlib.motion.synthetic import constant_velocity
from dwamlib.utils.io import atomic_write_json
from dwamlib.viz.motion import plot_flow_history


def _interior(mask: np.ndarray, margin: int = 4) -> np.ndarray:
    """The mask eroded by ``margin`` px, on the 64x64 flow grid."""
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)


def run(out: str | Path = "results/demo", speeds: tuple[float, float] = (0.25, 0.5)) -> dict:
    from matplotlib.figure import Figure  # no pyplot: the caller's backend stays as it is

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = MotionConfig()
    t = cfg.history_span + 4
    obs, seqs = [], []
    for s in speeds:
        seq = constant_velocity(t + 1, (s, 0.5 * s), start=(4.0, 8.0), object_size=30, seed=7)
        seqs.append(seq)
        obs.append(motion_observation(seq.frames, seq.timestamps, t, cfg))
    diff = np.abs(obs[0].flow_rgb.astype(int) - obs[1].flow_rgb.astype(int)).max(-1)
    starts = obs[0].intervals[:, 0]
    on_object = np.stack([_interior(seqs[0].masks[i] & seqs[1].masks[i]) for i in starts])
    # the exact statement: rho(a U) = rho(U) for one and the same field
    masked = masked_flow(seqs[0].frames[starts[-1]], seqs[0].frames[t], cfg)
    exact = np.abs(
        render_flow(masked, cfg).astype(int)
        - render_flow(masked.scaled(speeds[1] / speeds[0]), cfg).astype(int)
    ).max()
    speed_ratio = obs[1].features[:, 7] / np.maximum(obs[0].features[:, 7], 1e-9)
    fig = Figure(figsize=(12, 5.4))
    axes = fig.subplots(2, cfg.history_count + 1)
    for row, (o, seq, s) in enumerate(zip(obs, seqs, speeds, strict=True)):
        plot_flow_history(o, seq.frames[t], axes=axes[row])
        axes[row, -1].set_title(f"O_t, object at {s} px/frame", fontsize=9)
    fig.suptitle(
        f"same direction, {speeds[1] / speeds[0]:g}x the speed: the renderings agree, "
        f"the mean speed descriptor differs {np.median(speed_ratio):.2f}x"
    )
    fig.tight_layout()
    fig_path = out / "flow_history_two_speeds.png"
    fig.savefig(fig_path, dpi=110)
    summary = {
        "speeds_px_per_frame": list(speeds),
        "median_rendering_difference_on_object": float(np.median(diff[on_object])),
        "max_rendering_difference_scaled_field": int(exact),
        "mean_speed_px_per_s": [o.features[:, 7].tolist() for o in obs],
        "speed_ratio": speed_ratio.tolist(),
        "figure": str(fig_path),
    }
    atomic_write_json(out / "demo_summary.json", summary)
    print(
        f"mean speed (px/s) per interval at {speeds[0]} px/frame: "
        f"{np.round(obs[0].features[:, 7], 2).tolist()}"
    )
    print(
        f"mean speed (px/s) per interval at {speeds[1]} px/frame: "
        f"{np.round(obs[1].features[:, 7], 2).tolist()}"
    )
    print(f"speed ratio {np.round(speed_ratio, 3).tolist()} (true {speeds[1] / speeds[0]:g})")
    print(
        f"rendering difference: {exact} grey levels at most between rho(U) and "
        f"rho({speeds[1] / speeds[0]:g} U); median "
        f"{summary['median_rendering_difference_on_object']:.0f} on the object between the two "
        f"real episodes (Farneback is not exactly linear in the speed)"
    )
    print(f"wrote {fig_path} and {out / 'demo_summary.json'}")
    return summary
