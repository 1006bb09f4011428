"""ms per query of the full policy by part (motion, VAE, text, denoising), driving the robot.

Not a trial experiment: ``reproduce`` measures it beside them (``bench latency`` is the
benchmark with more detail).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dwamlib.policy import Policy
from dwamlib.rollout import EVAL_SEED_OFFSET
from dwamlib.sim import make_env


def measure(policy: Path, queries: int) -> dict:
    """ms per query by part over ``queries`` queries, a query every 4 control steps (2 threads,
    after 3 warm-up queries)."""

    torch.set_num_threads(2)
    pol = Policy.load(policy)
    env = make_env("tt_cube", cameras=pol.cameras, image_size=pol.image_size)
    parts = {k: [] for k in ("motion", "vae", "text", "denoise", "total")}
    seed, n = EVAL_SEED_OFFSET, -3
    while n < queries:
        obs, hist, k = env.reset(seed), pol.new_history(), 0
        while not env.done and n < queries:
            hist.push(obs.images[pol.camera], obs.time)
            if k % 4 == 0:
                chunk = pol(obs.images, obs.state, hist, obs.instruction)
                n += 1
                if n > 0:
                    for key in parts:
                        parts[key].append(getattr(pol.timing, key))
            obs, _ = env.step(chunk[k % 4])
            k += 1
        seed += 1
    env.close()
    out = {
        k: {"mean_ms": float(np.mean(v)), "p95_ms": float(np.percentile(v, 95))}
        for k, v in parts.items()
    }
    return out | {"queries": queries}
