"""Configuration of the dual-path motion representation.

Defaults are the paper's (appendix "Motion Representation Construction"; the paper's Section 3.2):
K = 4 history intervals of Delta = 4 policy steps, Farneback flow on 64x64 grayscale frames,
a forward-backward consistency check, and a rendering scaled by the 99th-percentile magnitude.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

StatisticsOver = Literal["valid", "field"]


@dataclass(frozen=True)
class MotionConfig:
    """How history flow frames and kinematic descriptors are built.

    ``statistics_over`` chooses where the descriptor statistics and the rendering scale are
    computed: ``"valid"`` over the reliable pixels only (the paper's Omega_k), ``"field"`` over
    the whole filtered field with rejected pixels counted as zeros (the authors' public release,
    whose rendering also truncates hue and value to integer levels where dwamlib rounds).
    """

    # history sampling (paper: n_k = t - (K - k) * Delta)
    history_count: int = 4  # K: number of history intervals handed to the model
    policy_stride: int = 4  # Delta: policy steps between consecutive endpoints
    compute_size: tuple[int, int] = (64, 64)  # (height, width) of the flow grid
    # OpenCV Farneback parameters (paper appendix)
    pyr_scale: float = 0.5
    levels: int = 3
    winsize: int = 15
    iterations: int = 3
    poly_n: int = 5
    poly_sigma: float = 1.2
    flags: int = 0
    # forward-backward check: |U + V'|^2 <= rel * (|U|^2 + |V'|^2) + abs
    fb_relative_error: float = 0.01
    fb_absolute_error: float = 0.5
    min_reliable_fraction: float = 0.1  # below this the whole interval is invalid
    # rendering rho: value = min(|U| / q, 1), q = percentile of the magnitude
    percentile: float = 99.0
    render_scale: float | None = None  # fixed q in flow-grid pixels instead of the percentile
    # descriptor statistics: dimension 4 is this percentile of |d| (paper: p99)
    descriptor_percentile: float = 99.0
    statistics_over: StatisticsOver = "valid"

    def __post_init__(self) -> None:
        def need(cond: bool, field: str, value: object, why: str) -> None:
            if not cond:
                raise ValueError(f"MotionConfig.{field}={value!r} is invalid: {why}")

        for name in ("history_count", "policy_stride", "levels", "winsize", "iterations"):
            v = getattr(self, name)
            need(
                isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                name,
                v,
                "must be an integer >= 1",
            )
        size = self.compute_size
        need(
            isinstance(size, tuple)
            and len(size) == 2
            and all(isinstance(s, int) and s >= 8 for s in size),
            "compute_size",
            size,
            "must be a (height, width) tuple of integers >= 8",
        )
        need(0.0 < self.pyr_scale < 1.0, "pyr_scale", self.pyr_scale, "must lie in (0, 1)")
        need(self.poly_n in (5, 7), "poly_n", self.poly_n, "OpenCV supports 5 or 7")
        need(self.poly_sigma > 0, "poly_sigma", self.poly_sigma, "must be > 0")
        need(self.winsize % 2 == 1, "winsize", self.winsize, "must be odd")
        for name in ("fb_relative_error", "fb_absolute_error"):
            v = getattr(self, name)
            need(math.isfinite(v) and v >= 0, name, v, "must be a finite number >= 0")
        need(
            0.0 <= self.min_reliable_fraction <= 1.0,
            "min_reliable_fraction",
            self.min_reliable_fraction,
            "must lie in [0, 1]",
        )
        for name in ("percentile", "descriptor_percentile"):
            v = getattr(self, name)
            need(0.0 < v <= 100.0, name, v, "must lie in (0, 100]")
        need(
            self.render_scale is None
            or (math.isfinite(self.render_scale) and self.render_scale > 0),
            "render_scale",
            self.render_scale,
            "must be None or a finite number > 0",
        )
        need(
            self.statistics_over in ("valid", "field"),
            "statistics_over",
            self.statistics_over,
            "must be 'valid' (paper) or 'field' (public release)",
        )

    @property
    def history_span(self) -> int:
        """Policy steps from the first endpoint (with the predecessor interval) to t."""
        return (self.history_count + 1) * self.policy_stride

    @property
    def scale_label(self) -> str:
        """The rendering scale in words: ``p99`` or ``fixed 3.6 px``."""
        if self.render_scale is not None:
            return f"fixed {self.render_scale:g} px"
        return f"p{self.percentile:g}"

    def farneback_kwargs(self) -> dict:
        """Keyword arguments for ``cv2.calcOpticalFlowFarneback``."""
        return dict(
            pyr_scale=self.pyr_scale,
            levels=self.levels,
            winsize=self.winsize,
            iterations=self.iterations,
            poly_n=self.poly_n,
            poly_sigma=self.poly_sigma,
            flags=self.flags,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["compute_size"] = list(self.compute_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> MotionConfig:
        d = dict(d)
        if "compute_size" in d:
            d["compute_size"] = tuple(d["compute_size"])
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"MotionConfig got unknown fields: {sorted(unknown)}")
        return cls(**d)
