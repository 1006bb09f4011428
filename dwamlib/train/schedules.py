"""Schedules of the training recipe (the paper's appendix "Multi-Stage
Training Procedure").

- learning rate: linear warmup, then cosine decay to ``min_lr_ratio`` of the peak;
- Stage-1 distillation weights: hidden and motion 0.2, then 0.1 from progress 0.35, then 0 from
  progress 0.75 (the ground-truth flow-matching weight stays 1.0);
- Stage-3 video-loss weight lambda_v: annealed 0.01 -> 0.001 over the first steps (paper: 2,000);
- the Stage-1 timestep sampler of the public release: a mixture of uniform (weight 0.25) and three
  bumps centred at 0.25 / 0.50 / 0.75 (weights 1.0 / 1.25 / 0.75, width 0.22);
- sigma-dependent loss weights with floors: ground truth up to sigma 0.75 (softness 0.12, floor
  0.25); hidden centred 0.5 (width 0.25, floor 0.2); motion centred 0.5 (width 0.3, floor 0.2).

Where the release leaves a shape open, dwamlib uses a logistic step for "up to sigma 0.75 with
softness 0.12", Gaussian bumps for "centre and width", and Gaussian components (standard
deviation = width, truncated to (0, 1)) for the sampler.
"""

from __future__ import annotations

import math
from math import erf, sqrt

import numpy as np
import torch


def lr_factor(step: int, total: int, warmup: int, min_lr_ratio: float) -> float:
    """Multiplier of the peak learning rate at ``step`` (0-based)."""
    if total < 1 or warmup < 0 or not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"bad schedule: total={total}, warmup={warmup}, min={min_lr_ratio}")
    if warmup and step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def distill_weight(progress: float) -> float:
    """Hidden- and motion-distillation weight at training progress in [0, 1]."""
    if progress < 0.35:
        return 0.2
    if progress < 0.75:
        return 0.1
    return 0.0


def lambda_v(step: int, anneal_steps: int, start: float = 0.01, end: float = 0.001) -> float:
    """Stage-3 video-loss weight: linear from ``start`` to ``end`` over ``anneal_steps``."""
    if anneal_steps <= 0:
        return end
    f = min(step / anneal_steps, 1.0)
    return start + (end - start) * f


MIXTURE = ((None, 0.25), (0.25, 1.0), (0.50, 1.25), (0.75, 0.75))  # (centre or uniform, weight)
MIXTURE_WIDTH = 0.22


def mixture_density(s: np.ndarray) -> np.ndarray:
    """The (unnormalised over truncation) density of the timestep sampler on (0, 1)."""
    s = np.asarray(s, float)
    total = sum(w for _, w in MIXTURE)
    dens = np.zeros_like(s)
    for c, w in MIXTURE:
        if c is None:
            dens += w / total
        else:
            z = 0.5 * (
                erf((1 - c) / (MIXTURE_WIDTH * sqrt(2))) - erf(-c / (MIXTURE_WIDTH * sqrt(2)))
            )
            g = np.exp(-0.5 * ((s - c) / MIXTURE_WIDTH) ** 2) / (MIXTURE_WIDTH * sqrt(2 * math.pi))
            dens += (w / total) * g / z
    return dens


def sample_mixture(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """n noise levels in (0, 1) from the timestep mixture."""
    weights = torch.tensor([w for _, w in MIXTURE])
    comp = torch.multinomial(weights / weights.sum(), n, replacement=True, generator=generator)
    out = torch.rand(n, generator=generator)
    for i, (c, _) in enumerate(MIXTURE):
        if c is None:
            continue
        idx = (comp == i).nonzero(as_tuple=True)[0]
        vals = torch.empty(0)
        while vals.numel() < idx.numel():  # rejection sampling of the truncated Gaussian
            cand = c + MIXTURE_WIDTH * torch.randn(2 * idx.numel() + 8, generator=generator)
            vals = torch.cat([vals, cand[(cand > 0) & (cand < 1)]])
        out[idx] = vals[: idx.numel()]
    return out.clamp(1e-4, 1 - 1e-4)


def gt_weight(sigma: torch.Tensor) -> torch.Tensor:
    """Ground-truth flow-matching weight: ~1 up to sigma 0.75, falling to the floor 0.25."""
    return 0.25 + 0.75 * torch.sigmoid((0.75 - sigma) / 0.12)


def hidden_weight(sigma: torch.Tensor) -> torch.Tensor:
    return 0.2 + 0.8 * torch.exp(-(((sigma - 0.5) / 0.25) ** 2))


def motion_weight(sigma: torch.Tensor) -> torch.Tensor:
    return 0.2 + 0.8 * torch.exp(-(((sigma - 0.5) / 0.3) ** 2))
