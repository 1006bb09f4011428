"""The 12-D kinematic descriptors m_k and their standardisation.

Paper "Kinematic Token Conditioning" and appendix "Kinematic Descriptor Construction"
(the paper's Section 3.2). For interval k with displacement statistics
``(mean dx, mean dy, mean |d|, p99 |d|)`` and duration dt_k = tau_k - tau_{k-1}:

    m_k = [mean dx, mean dy, mean |d|, p99 |d|,          flow-grid pixels
           dt,                                          seconds
           vx, vy, mean speed, p99 speed,               px / s   (v = d / dt)
           ax, ay, |a|]                                 px / s^2

with ``a_k = (v_k - v_{k-1}) / (c_k - c_{k-1})`` on the mean velocity vector (vx, vy) and
interval centres c_k. An invalid interval has all twelve values zero; an interval without a valid
predecessor has its three acceleration values zero and ``acceleration_valid`` False. The model
replaces those with learned embeddings.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dwamlib.utils.io import atomic_write_json

DESCRIPTOR_NAMES: tuple[str, ...] = (
    "mean_dx",
    "mean_dy",
    "mean_disp",
    "p99_disp",
    "dt",
    "mean_vx",
    "mean_vy",
    "mean_speed",
    "p99_speed",
    "ax",
    "ay",
    "accel",
)
DESCRIPTOR_UNITS: tuple[str, ...] = ("px",) * 4 + ("s",) + ("px/s",) * 4 + ("px/s^2",) * 3
ACCELERATION_DIMS = slice(9, 12)
NUM_DESCRIPTORS = 12


def kinematic_descriptors(
    stats: np.ndarray, t_start: np.ndarray, t_end: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn per-interval displacement statistics and physical timestamps into descriptors.

    Interval i's predecessor is interval i - 1. An interval is invalid when its ``valid`` flag is
    False, a timestamp or statistic is not finite, or ``dt <= 0``; nothing is ever divided by zero.

    Args:
        stats: (N, 4) from ``interval_statistics``.
        t_start, t_end: (N,) physical start and end times in seconds.
        valid: (N,) bool, whether the flow of the interval passed its quality check.

    Returns:
        features (N, 12) float32, interval_valid (N,) bool, acceleration_valid (N,) bool.
    """
    stats = np.asarray(stats, np.float64)
    t_start = np.asarray(t_start, np.float64)
    t_end = np.asarray(t_end, np.float64)
    valid = np.asarray(valid)
    if stats.ndim != 2 or stats.shape[1] != 4:
        raise ValueError(f"stats must have shape (N, 4), got {stats.shape}")
    n = stats.shape[0]
    for name, arr in (("t_start", t_start), ("t_end", t_end), ("valid", valid)):
        if arr.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},) to match stats, got {arr.shape}")
    if valid.dtype != bool:
        raise TypeError(f"valid must be a bool array, got dtype {valid.dtype}")

    with np.errstate(invalid="ignore", over="ignore"):
        dt = t_end - t_start
        interval_valid = (
            valid
            & np.isfinite(t_start)
            & np.isfinite(t_end)
            & np.isfinite(stats).all(axis=1)
            & (dt > 0)
        )
    safe_dt = np.where(interval_valid, dt, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        velocity = stats / safe_dt[:, None]  # (N, 4): vx, vy, mean speed, p99 speed
    interval_valid &= np.isfinite(velocity).all(axis=1)

    with np.errstate(over="ignore", invalid="ignore"):
        centre = 0.5 * (t_start + t_end)
    accel = np.zeros((n, 3))
    acceleration_valid = np.zeros(n, bool)
    if n > 1:
        with np.errstate(over="ignore", invalid="ignore"):
            dc = centre[1:] - centre[:-1]
        ok = interval_valid[1:] & interval_valid[:-1] & np.isfinite(dc) & (dc > 0)
        safe_dc = np.where(ok, dc, 1.0)
        with np.errstate(over="ignore", invalid="ignore"):
            a_vec = (velocity[1:, :2] - velocity[:-1, :2]) / safe_dc[:, None]
            a_norm = np.linalg.norm(a_vec, axis=1)
        ok &= np.isfinite(a_vec).all(axis=1) & np.isfinite(a_norm)
        accel[1:, :2] = np.where(ok[:, None], a_vec, 0.0)
        accel[1:, 2] = np.where(ok, a_norm, 0.0)
        acceleration_valid[1:] = ok

    features = np.concatenate([stats, dt[:, None], velocity, accel], axis=1)
    features[~interval_valid] = 0.0
    features[~acceleration_valid, ACCELERATION_DIMS] = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        features = features.astype(np.float32)
    # float64 values beyond float32's range become inf on the cast: treat them as invalid
    overflow = ~np.isfinite(features).all(axis=1)
    if overflow.any():
        interval_valid &= ~overflow
        acceleration_valid &= ~overflow
        if n > 1:
            acceleration_valid[1:] &= interval_valid[:-1]
        features[~interval_valid] = 0.0
        features[~acceleration_valid, ACCELERATION_DIMS] = 0.0
    return features, interval_valid, acceleration_valid


@dataclass
class DescriptorStats:
    """Per-dimension mean and standard deviation of the descriptors over a training set.

    Fitted over all valid intervals; the acceleration dimensions only over intervals with a valid
    acceleration (the paper's appendix "Kinematic Descriptor Construction"). Stored with every
    checkpoint as JSON.
    """

    mean: np.ndarray  # (12,)
    std: np.ndarray  # (12,)
    count: int = 0  # valid intervals seen
    acceleration_count: int = 0  # intervals with a valid acceleration seen

    min_std = 1e-6

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, np.float64).reshape(-1)
        self.std = np.asarray(self.std, np.float64).reshape(-1)
        for name, arr in (("mean", self.mean), ("std", self.std)):
            if arr.shape != (NUM_DESCRIPTORS,):
                raise ValueError(f"DescriptorStats.{name} must have 12 values, got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"DescriptorStats.{name} has non-finite values: {arr}")
        if (self.std <= 0).any():
            raise ValueError(f"DescriptorStats.std must be positive, got {self.std}")

    @classmethod
    def fit(
        cls, features: np.ndarray, interval_valid: np.ndarray, acceleration_valid: np.ndarray
    ) -> DescriptorStats:
        """Fit on features (..., 12) with masks (...). Dimensions with no spread get std 1."""
        f = np.asarray(features, np.float64).reshape(-1, NUM_DESCRIPTORS)
        iv = np.asarray(interval_valid, bool).reshape(-1)
        av = np.asarray(acceleration_valid, bool).reshape(-1) & iv
        if iv.shape[0] != f.shape[0] or av.shape[0] != f.shape[0]:
            raise ValueError("features and masks must describe the same intervals")
        if not iv.any():
            raise ValueError("cannot fit DescriptorStats: no valid interval in the data")
        mean = np.zeros(NUM_DESCRIPTORS)
        std = np.ones(NUM_DESCRIPTORS)
        mean[:9] = f[iv, :9].mean(axis=0)
        std[:9] = f[iv, :9].std(axis=0)
        if av.any():
            mean[9:] = f[av, 9:].mean(axis=0)
            std[9:] = f[av, 9:].std(axis=0)
        std = np.where(std < cls.min_std, 1.0, std)
        return cls(mean, std, int(iv.sum()), int(av.sum()))

    def standardise(
        self, features: np.ndarray, interval_valid: np.ndarray, acceleration_valid: np.ndarray
    ) -> np.ndarray:
        """(features - mean) / std as float32, with masked entries set to zero."""
        f = (np.asarray(features, np.float64) - self.mean) / self.std
        iv = np.asarray(interval_valid, bool)
        av = np.asarray(acceleration_valid, bool)
        f[~iv] = 0.0
        f[..., ACCELERATION_DIMS][~av] = 0.0
        return f.astype(np.float32)

    def unstandardise(self, standardised: np.ndarray) -> np.ndarray:
        return (np.asarray(standardised, np.float64) * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "names": list(DESCRIPTOR_NAMES),
            "units": list(DESCRIPTOR_UNITS),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "count": self.count,
            "acceleration_count": self.acceleration_count,
        }

    @classmethod
    def from_dict(cls, d: dict) -> DescriptorStats:
        missing = {"mean", "std"} - set(d)
        if missing:
            raise ValueError(f"descriptor statistics lack the fields {sorted(missing)}")
        if "names" in d and tuple(d["names"]) != DESCRIPTOR_NAMES:
            raise ValueError(f"descriptor statistics are for other dimensions: {d['names']}")
        return cls(
            np.asarray(d["mean"]),
            np.asarray(d["std"]),
            int(d.get("count", 0)),
            int(d.get("acceleration_count", 0)),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write as JSON, atomically."""
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> DescriptorStats:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"descriptor statistics not found: {path}") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is not valid JSON descriptor statistics: {e}") from None
        try:
            return cls.from_dict(d)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: {e}") from None

    def table(self) -> str:
        """A markdown table of the statistics (compare the paper's appendix table)."""
        rows = ["| dim | name | unit | mean | std |", "|---|---|---|---|---|"]
        for i, (n, u) in enumerate(zip(DESCRIPTOR_NAMES, DESCRIPTOR_UNITS, strict=True)):
            rows.append(f"| {i} | {n} | {u} | {self.mean[i]:.4g} | {self.std[i]:.4g} |")
        return "\n".join(rows)
