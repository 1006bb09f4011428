"""Conditional flow matching (the paper's Section 3.1 and appendix "DynamicWAM Model
Configuration").

dwamlib's convention: ``x_s = (1 - s) x + s eps`` with s = 1 pure noise and s = 0 data; the model
predicts the velocity ``u = eps - x``; sampling integrates ``dx/ds = u`` from s = 1 down to 0 with
Euler steps. Training draws s from 1000 discrete timesteps and shifts it,
``s' = shift s / (1 + (shift - 1) s)`` with shift 5; inference uses the same schedule as diffusers'
``FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)``.
"""

from __future__ import annotations

import torch


def shift_sigma(s: torch.Tensor | float, shift: float = 5.0):
    return shift * s / (1 + (shift - 1) * s)


def sigma_schedule(num_steps: int, shift: float = 5.0, train_timesteps: int = 1000) -> torch.Tensor:
    """Decreasing sigmas (num_steps + 1,) from 1 to 0, as diffusers' FlowMatchEulerDiscrete."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    s_min = shift_sigma(1.0 / train_timesteps, shift)  # the smallest shifted training sigma
    t = torch.linspace(1.0, s_min, num_steps, dtype=torch.float64)
    sig = shift_sigma(t, shift)
    return torch.cat([sig, torch.zeros(1, dtype=torch.float64)]).to(torch.float32)


def sample_sigmas(
    n: int,
    shift: float = 5.0,
    train_timesteps: int = 1000,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Training noise levels: a uniform discrete timestep in 1..1000, shifted: (n,)."""
    t = torch.randint(1, train_timesteps + 1, (n,), generator=generator).float() / train_timesteps
    return shift_sigma(t, shift)


def add_noise(x: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """x_s = (1 - s) x + s eps, with sigma broadcast from (B,) over x's trailing dims."""
    s = sigma.reshape(-1, *([1] * (x.dim() - 1))).to(x.dtype)
    return (1 - s) * x + s * noise


def velocity_target(x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    return noise - x
