"""History intervals at a chunk boundary: offline, per episode, and streaming.

Paper appendix "Temporal Sampling and Alignment" (the paper's Section 3.2). At policy step t the
history endpoints are ``n_k = t - (K - k) Delta`` for k = 0..K and interval k spans
``[n_{k-1}, n_k]``. dwamlib computes K + 1 intervals and returns the last K, so that the first
returned interval has a predecessor and can carry a valid acceleration. An interval whose start
lies before the episode's first frame is invalid: its rendering is black, its features are zero.
Durations come from the physical timestamps of the frames, never from frame counts.

Every interval is identified by its end frame e (it spans [e - Delta, e]), so the intervals of all
chunk boundaries of an episode are the T intervals ending at each frame: ``precompute_episode``
computes each of them once, and ``MotionHistory`` keeps the ones it has computed for the next query.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import zipfile
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dwamlib.motion.config import MotionConfig
from dwamlib.motion.descriptors import kinematic_descriptors
from dwamlib.motion.flow import (
    MaskedFlow,
    check_rgb,
    interval_statistics,
    masked_flow_gray,
    render_flow,
    to_flow_gray,
)
from dwamlib.utils.io import atomic_write_bytes

_DEFAULT = MotionConfig()


@dataclass(frozen=True)
class MotionObservation:
    """The motion inputs of one policy query (K intervals, oldest first).

    Attributes:
        flow_rgb: (K, h, w, 3) uint8 renderings R_1..R_K (black where invalid).
        features: (K, 12) float32 raw (not standardised) kinematic descriptors.
        interval_valid: (K,) bool.
        acceleration_valid: (K,) bool.
        pixel_valid: (K, h, w) bool reliability masks.
        intervals: (K, 2) int64 frame indices [start, end] (start may be negative = before onset).
        past_rgb: (K, H, W, 3) uint8 frames at the intervals' start points (black before the
            episode's first frame), or None; only a history built with ``keep_rgb`` fills it
            (the ``rgb_history`` control variant reads it).
    """

    flow_rgb: np.ndarray
    features: np.ndarray
    interval_valid: np.ndarray
    acceleration_valid: np.ndarray
    pixel_valid: np.ndarray
    intervals: np.ndarray
    past_rgb: np.ndarray | None = None


def past_frames(
    frame_of: Callable[[int], np.ndarray], starts: np.ndarray, shape: tuple[int, ...]
) -> np.ndarray:
    """The RGB frames (K, H, W, 3) uint8 at the intervals' start indices; black where an index
    is < 0 (before the episode's first frame: no frame is invented). ``frame_of(i)`` is only
    asked for indices >= 0; ``shape`` is one frame's (H, W, 3)."""
    black = np.zeros(shape, np.uint8)
    return np.stack([frame_of(int(s)) if s >= 0 else black for s in starts])


@dataclass(frozen=True)
class IntervalResult:
    """What is kept of one computed interval."""

    stats: np.ndarray  # (4,)
    flow_rgb: np.ndarray  # (h, w, 3) uint8
    pixel_valid: np.ndarray  # (h, w) bool
    quality_valid: bool
    reliable_fraction: float

    @classmethod
    def from_masked(cls, masked: MaskedFlow, cfg: MotionConfig) -> IntervalResult:
        return cls(
            interval_statistics(masked, cfg),
            render_flow(masked, cfg),
            masked.valid,
            masked.quality_valid,
            masked.reliable_fraction,
        )

    @classmethod
    def invalid(cls, cfg: MotionConfig) -> IntervalResult:
        h, w = cfg.compute_size
        return cls(
            np.zeros(4, np.float32),
            np.zeros((h, w, 3), np.uint8),
            np.zeros((h, w), bool),
            False,
            0.0,
        )


def history_ends(t: int, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """End frames of the K + 1 intervals computed at step t (oldest first): (K + 1,) int64.

    Interval j spans [ends[j] - Delta, ends[j]]; the last K are returned to the model, the first
    is the predecessor that gives the first returned interval its acceleration.
    """
    k, d = cfg.history_count, cfg.policy_stride
    return t - d * np.arange(k, -1, -1, dtype=np.int64)


def history_intervals(t: int, cfg: MotionConfig = _DEFAULT) -> np.ndarray:
    """The K + 1 intervals [start, end] computed at step t: (K + 1, 2) int64."""
    ends = history_ends(t, cfg)
    return np.stack([ends - cfg.policy_stride, ends], axis=1)


def _assemble(
    results: list[IntervalResult],
    intervals: np.ndarray,
    time_of: Callable[[int], float],
    cfg: MotionConfig,
) -> MotionObservation:
    """Descriptors over the K + 1 intervals, returning the last K as an observation.

    ``time_of(i)`` gives the physical time of frame i; it is only asked for frames i >= 0.
    """
    exists = intervals[:, 0] >= 0
    t_start = np.array(
        [time_of(int(s)) if ok else np.nan for s, ok in zip(intervals[:, 0], exists, strict=True)]
    )
    t_end = np.array(
        [time_of(int(e)) if ok else np.nan for e, ok in zip(intervals[:, 1], exists, strict=True)]
    )
    stats = np.stack([r.stats for r in results])
    valid = np.array([r.quality_valid for r in results], bool) & exists
    features, iv, av = kinematic_descriptors(stats, t_start, t_end, valid)
    sl = slice(1, None)
    return MotionObservation(
        flow_rgb=np.stack([r.flow_rgb for r in results[1:]]),
        features=features[sl],
        interval_valid=iv[sl],
        acceleration_valid=av[sl],
        pixel_valid=np.stack([r.pixel_valid for r in results[1:]]),
        intervals=intervals[sl].copy(),
    )


def check_episode(frames: np.ndarray, timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate (T, H, W, 3) uint8 frames and (T,) finite, non-decreasing timestamps."""
    if not isinstance(frames, np.ndarray) or frames.dtype != np.uint8:
        raise TypeError("frames must be a uint8 numpy array of shape (T, H, W, 3)")
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.shape[0] < 1:
        raise ValueError(f"frames must have shape (T, H, W, 3) with T >= 1, got {frames.shape}")
    timestamps = np.asarray(timestamps, np.float64)
    if timestamps.shape != (frames.shape[0],):
        raise ValueError(f"timestamps must have shape ({frames.shape[0]},), got {timestamps.shape}")
    if not np.isfinite(timestamps).all():
        raise ValueError("timestamps contain NaN or inf")
    if (np.diff(timestamps) < 0).any():
        i = int(np.argmax(np.diff(timestamps) < 0))
        raise ValueError(
            f"timestamps go backwards at index {i + 1}: {timestamps[i]} -> {timestamps[i + 1]}"
        )
    return frames, timestamps


def _check_step(t: object, length: int) -> int:
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
        raise TypeError(f"t must be an integer policy step, got {t!r}")
    if not 0 <= int(t) < length:
        raise IndexError(f"t={t} is outside the episode of {length} frames")
    return int(t)


def motion_observation(
    frames: np.ndarray, timestamps: np.ndarray, t: int, cfg: MotionConfig = _DEFAULT
) -> MotionObservation:
    """Motion inputs at step t of a recorded episode, computed from scratch.

    Args:
        frames: (T, H, W, 3) uint8 head-camera RGB at the policy rate.
        timestamps: (T,) physical times in seconds (finite, non-decreasing).
        t: the policy step (chunk boundary), 0 <= t < T.
    """
    frames, timestamps = check_episode(frames, timestamps)
    t = _check_step(t, len(frames))
    intervals = history_intervals(t, cfg)
    gray: dict[int, np.ndarray] = {}

    def g(i: int) -> np.ndarray:
        if i not in gray:
            gray[i] = to_flow_gray(frames[i], cfg)
        return gray[i]

    results = [
        IntervalResult.from_masked(masked_flow_gray(g(s), g(e), cfg), cfg)
        if s >= 0
        else IntervalResult.invalid(cfg)
        for s, e in intervals
    ]
    return _assemble(results, intervals, lambda i: float(timestamps[i]), cfg)


@dataclass
class EpisodeMotion:
    """Every interval of one episode, computed once (interval e spans [e - Delta, e]).

    ``observation(t)`` assembles the motion inputs of any step t from these tables and equals
    ``motion_observation(frames, timestamps, t, cfg)``.
    """

    cfg: MotionConfig
    timestamps: np.ndarray  # (T,)
    stats: np.ndarray  # (T, 4)
    flow_rgb: np.ndarray  # (T, h, w, 3) uint8
    pixel_valid: np.ndarray  # (T, h, w) bool
    quality_valid: np.ndarray  # (T,) bool
    reliable_fraction: np.ndarray  # (T,) float32

    def __len__(self) -> int:
        return len(self.timestamps)

    def _result(self, e: int) -> IntervalResult:
        if e - self.cfg.policy_stride < 0:
            return IntervalResult.invalid(self.cfg)
        return IntervalResult(
            self.stats[e],
            self.flow_rgb[e],
            self.pixel_valid[e],
            bool(self.quality_valid[e]),
            float(self.reliable_fraction[e]),
        )

    def observation(self, t: int) -> MotionObservation:
        t = _check_step(t, len(self))
        intervals = history_intervals(t, self.cfg)
        results = [self._result(int(e)) for e in intervals[:, 1]]
        return _assemble(results, intervals, lambda i: float(self.timestamps[i]), self.cfg)

    def descriptors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Features (T, K, 12), interval_valid (T, K), acceleration_valid (T, K) of every step."""
        obs = [self.observation(t) for t in range(len(self))]
        return (
            np.stack([o.features for o in obs]),
            np.stack([o.interval_valid for o in obs]),
            np.stack([o.acceleration_valid for o in obs]),
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the tables as a compressed ``.npz``, atomically."""
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            cfg=np.array(json.dumps(self.cfg.to_dict())),
            timestamps=self.timestamps,
            stats=self.stats,
            flow_rgb=self.flow_rgb,
            pixel_valid=self.pixel_valid,
            quality_valid=self.quality_valid,
            reliable_fraction=self.reliable_fraction,
        )
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, cfg: MotionConfig | None = None) -> EpisodeMotion:
        """Load tables written by ``save``; with ``cfg`` given, check it matches the file's. A
        truncated or foreign file raises ``ValueError`` naming it."""

        try:
            with np.load(path, allow_pickle=False) as z:
                stored = MotionConfig.from_dict(json.loads(str(z["cfg"])))
                tables = cls(
                    stored,
                    z["timestamps"],
                    z["stats"],
                    z["flow_rgb"],
                    z["pixel_valid"],
                    z["quality_valid"],
                    z["reliable_fraction"],
                )
        except FileNotFoundError:
            raise FileNotFoundError(f"motion file not found: {path}") from None
        except (zipfile.BadZipFile, zlib.error, KeyError, EOFError, OSError, TypeError) as e:
            raise ValueError(
                f"{path} is not a readable motion file ({type(e).__name__}: {e}); delete it and "
                "rerun `python -m dwamlib collect` with the same --out to compute it again"
            ) from None
        if cfg is not None and cfg != stored:
            raise ValueError(f"{path} was computed with {stored}, not {cfg}")
        return tables


def precompute_episode(
    frames: np.ndarray,
    timestamps: np.ndarray,
    cfg: MotionConfig = _DEFAULT,
    *,
    progress: bool = False,
) -> EpisodeMotion:
    """Compute every distinct interval of an episode once (2 Farneback calls per frame).

    Each frame is resized and converted to grayscale once; the interval ending at frame e uses
    frames e - Delta and e. ``progress=True`` shows a tqdm bar.
    """
    frames, timestamps = check_episode(frames, timestamps)
    n, d = len(frames), cfg.policy_stride
    h, w = cfg.compute_size
    gray = [to_flow_gray(f, cfg) for f in frames]
    stats = np.zeros((n, 4), np.float32)
    flow_rgb = np.zeros((n, h, w, 3), np.uint8)
    pixel_valid = np.zeros((n, h, w), bool)
    quality = np.zeros(n, bool)
    fraction = np.zeros(n, np.float32)
    ends = range(d, n)
    if progress:
        ends = tqdm(ends, desc="history flow", unit="interval", leave=False)
    for e in ends:
        r = IntervalResult.from_masked(masked_flow_gray(gray[e - d], gray[e], cfg), cfg)
        stats[e], flow_rgb[e], pixel_valid[e] = r.stats, r.flow_rgb, r.pixel_valid
        quality[e], fraction[e] = r.quality_valid, r.reliable_fraction
    return EpisodeMotion(cfg, timestamps, stats, flow_rgb, pixel_valid, quality, fraction)


MAX_FRAME_GAP_S = 10.0  # consecutive frames further apart than this are not one stream


class MotionHistory:
    """Streaming motion history for a running robot.

    Call ``push(frame_rgb, timestamp)`` once per policy step and ``observation()`` whenever the
    policy is queried. Intervals are computed lazily at query time and kept until they fall out of
    the history window, so querying every Delta steps costs one new interval, not K + 1. The output
    equals ``motion_observation`` on the same frames and timestamps.
    """

    def __init__(self, cfg: MotionConfig = _DEFAULT, *, keep_rgb: bool = False):
        self.cfg = cfg
        self.keep_rgb = keep_rgb  # also keep the RGB frames: observations carry ``past_rgb``
        self.reset()

    def reset(self) -> None:
        """Forget every frame (start of a new episode)."""
        window = self.cfg.history_span + 1
        self._gray: deque[np.ndarray] = deque(maxlen=window)
        self._times: deque[float] = deque(maxlen=window)
        self._rgb: deque[np.ndarray] = deque(maxlen=window if self.keep_rgb else 0)
        self._cache: dict[int, IntervalResult] = {}
        self._count = 0
        self._shape: tuple[int, ...] | None = None
        self.intervals_computed = 0  # Farneback pairs run so far (for benchmarks and tests)

    def __len__(self) -> int:
        """Frames pushed since the last reset."""
        return self._count

    def push(self, frame_rgb: np.ndarray, timestamp: float) -> None:
        """Add the newest head-camera frame (H, W, 3) uint8 and its physical time in seconds."""
        frame_rgb = check_rgb(frame_rgb, "frame_rgb")
        if self._shape is not None and frame_rgb.shape != self._shape:
            raise ValueError(f"frame_rgb has shape {frame_rgb.shape}, earlier frames {self._shape}")
        try:
            ts = float(timestamp)
        except (TypeError, ValueError):
            raise TypeError(f"timestamp must be a number of seconds, got {timestamp!r}") from None
        if not math.isfinite(ts):
            raise ValueError(f"timestamp must be finite, got {timestamp!r}")
        if self._times and ts < self._times[-1]:
            raise ValueError(f"timestamp {ts} goes backwards (previous {self._times[-1]})")
        if self._times and ts - self._times[-1] > MAX_FRAME_GAP_S:
            raise ValueError(
                f"timestamp {ts} is {ts - self._times[-1]:.3g} s after the previous frame "
                f"(more than {MAX_FRAME_GAP_S:g} s): timestamps must be seconds, not "
                "milliseconds or nanoseconds (divide by 1e3 or 1e9); after a real pause, start "
                "a new MotionHistory"
            )
        self._shape = frame_rgb.shape
        self._gray.append(to_flow_gray(frame_rgb, self.cfg))
        self._times.append(ts)
        if self.keep_rgb:
            self._rgb.append(frame_rgb.copy())
        self._count += 1
        oldest_needed = self._count - 1 - self.cfg.history_count * self.cfg.policy_stride
        for e in [e for e in self._cache if e < oldest_needed]:
            del self._cache[e]

    def _frame(self, i: int) -> np.ndarray:
        return self._gray[i - (self._count - len(self._gray))]

    def observation(self) -> MotionObservation:
        """Motion inputs at the newest frame."""
        if self._count == 0:
            raise RuntimeError("MotionHistory.observation() called before any push()")
        t = self._count - 1
        intervals = history_intervals(t, self.cfg)
        results = []
        for s, e in intervals:
            s, e = int(s), int(e)
            if s < 0:
                results.append(IntervalResult.invalid(self.cfg))
                continue
            if e not in self._cache:
                masked = masked_flow_gray(self._frame(s), self._frame(e), self.cfg)
                self._cache[e] = IntervalResult.from_masked(masked, self.cfg)
                self.intervals_computed += 1
            results.append(self._cache[e])
        base = self._count - len(self._times)
        obs = _assemble(results, intervals, lambda i: self._times[i - base], self.cfg)
        if not self.keep_rgb:
            return obs
        rgb = past_frames(lambda i: self._rgb[i - base], obs.intervals[:, 0], self._shape)
        return dataclasses.replace(obs, past_rgb=rgb)
