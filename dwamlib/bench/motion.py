"""``python -m dwamlib bench motion``: cost of the motion pipeline on one thread.

Measures ms per policy query for (a) recomputing all K + 1 intervals from scratch
(``motion_observation``), (b) the streaming ``MotionHistory`` queried every 16 steps and (c) every
4 steps (push costs included and shown apart), and the frames per second of the episode-level
precompute. Frames come from a synthetic textured scene at the given camera resolution.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from dwamlib.motion import MotionConfig, MotionHistory, motion_observation, precompute_episode
from dwamlib.motion.synthetic import constant_velocity


def _episode(num_frames: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    seq = constant_velocity(
        num_frames,
        (0.4 * size / 64, 0.15 * size / 64),
        size=(size, size),
        object_size=size // 2,
        start=(size * 0.05, size * 0.2),
        seed=0,
    )
    return seq.frames, seq.timestamps


def _streaming(frames, timestamps, cfg, every: int) -> dict:
    hist = MotionHistory(cfg)
    push_s = query_s = 0.0
    queries = 0
    for t in range(len(frames)):
        t0 = time.perf_counter()
        hist.push(frames[t], timestamps[t])
        t1 = time.perf_counter()
        push_s += t1 - t0
        if t % every == every - 1 and t >= cfg.history_span:
            hist.observation()
            query_s += time.perf_counter() - t1
            queries += 1
    per_query = (push_s + query_s) / max(queries, 1)  # every frame's push is paid by a query
    return {
        "ms_per_query": 1e3 * per_query,
        "ms_observation_only": 1e3 * query_s / max(queries, 1),
        "ms_push_per_frame": 1e3 * push_s / len(frames),
        "queries": queries,
    }


def run(num_frames: int = 400, size: int = 128, queries: int = 100, quick: bool = False) -> dict:
    """Run the benchmark and return its numbers (also printed)."""
    if quick:
        num_frames, queries = 80, 10
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cfg = MotionConfig()
        frames, ts = _episode(num_frames, size)
        steps = np.linspace(cfg.history_span, num_frames - 1, queries).astype(int)
        t0 = time.perf_counter()
        for t in steps:
            motion_observation(frames, ts, int(t), cfg)
        full_ms = 1e3 * (time.perf_counter() - t0) / len(steps)
        every16 = _streaming(frames, ts, cfg, 16)
        every4 = _streaming(frames, ts, cfg, 4)
        t0 = time.perf_counter()
        precompute_episode(frames, ts, cfg)
        fps = num_frames / (time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    res = {
        "camera_size": size,
        "frames": num_frames,
        "full_recompute_ms_per_query": full_ms,
        "streaming_every16": every16,
        "streaming_every4": every4,
        "precompute_frames_per_s": fps,
    }
    print(
        f"motion pipeline, one thread, {size}x{size} camera frames -> 64x64 flow grid, K=4, Delta=4"
    )
    print(f"{'mode':<36}{'ms / query':>12}{'vs full':>10}")
    print(f"{'(a) full recomputation (10 calls)':<36}{full_ms:>12.2f}{1.0:>10.2f}")
    for name, r in (
        ("(b) streaming, query every 16 steps", every16),
        ("(c) streaming, query every 4 steps", every4),
    ):
        print(
            f"{name:<36}{r['ms_per_query']:>12.2f}{full_ms / r['ms_per_query']:>10.2f}"
            f"   (observation {r['ms_observation_only']:.2f} ms + pushes, "
            f"{r['ms_push_per_frame']:.3f} ms / frame)"
        )
    print(f"episode precompute: {fps:.0f} frames/s")
    return res
