"""Real-time chunking by guided inpainting (Black et al. 2025), in dwamlib's sigma convention.

The paper's Section 3.4 and appendix "RTC-Based Asynchronous Execution"; `docs/rtc.md`. While chunk
n+1 is being computed the robot executes ``d`` more actions of
chunk n (``d`` = the inference delay in control steps), so the first ``d`` actions of the new chunk
are already fixed, and the next few should stay close to what chunk n planned. RTC samples the new
chunk as an inpainting problem: at every denoising step the velocity is corrected so that the
clean estimate's prefix moves towards the previous chunk ``y``, with weights ``w_i`` that are 1 on
the frozen prefix, decay over the overlap and are 0 on the free tail.

Conventions. The reference is written with a time ``t`` running from noise (0) to data (1) and a
velocity ``v`` pointing towards the data: ``x1 = x_t + (1 - t) v``. dwamlib uses ``sigma = 1 - t``
(1 = noise, 0 = data) and ``u = eps - x = -v``, so the clean estimate is ``x0 = x - sigma u``, the
correction ``c = (d x0 / d x)^T [(y - x0) * w]`` is the same vector, and the guided velocity is
``u' = u - g c`` (the reference's ``v' = v + g c``) with the guidance weight

    g(t) = min(beta, (1 - t) / t * (t^2 + (1 - t)^2) / (1 - t)^2),   t = 1 - sigma,

non-finite values (t = 0) mapped to beta. ``c`` is the true vector-Jacobian product through the
velocity field (``torch.autograd.grad`` with the field evaluated under autograd); the identity
approximation (``guidance="identity"``, stop-gradient: ``c = (y - x0) * w``, no backward pass,
as lerobot's RTC implements it) is the cheaper alternative, named ``rtc_sg`` among the
executions.

Baselines: ``naive_denoise`` (asynchronous switching without guidance: the new chunk replaces
the old one after dropping the executed actions), ``hard_masked_denoise`` (hard prefix masking:
the frozen prefix is overwritten with ``y`` noised to the current sigma after every step) and
``blend_chunks`` (a post-hoc blend of the old chunk into the new one over a 4-step overlap with a
weight decaying from 0.5). When a chunk is requested and which weights its prefix gets is the RTC
contract of ``dwamlib.rtc.contract``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from dwamlib.model.flow_matching import sigma_schedule

SCHEDULES = ("ones", "zeros", "linear", "exp")
# how the correction passes through the velocity field: the true vector-Jacobian product, or
# the identity (stop-gradient: no backward pass, as lerobot's RTC does)
GUIDANCE = ("vjp", "identity")


def check_guidance(guidance: str) -> str:
    if guidance not in GUIDANCE:
        raise ValueError(f"guidance must be one of {GUIDANCE}, got {guidance!r}")
    return guidance


def prefix_weights(start: int, end: int, total: int, schedule: str = "exp") -> torch.Tensor:
    """Weights (total,) over a chunk: 1 for i < start, 0 for i >= end, and in between

    ``ones``: 1; ``zeros``: 0; ``linear``: ``clip((start - 1 - i) / (end - start + 1) + 1, 0, 1)``;
    ``exp``: the linear weight w mapped to ``w (e^w - 1) / (e - 1)``.
    (start 2, end 6, total 10, linear: 1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0.)
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if not (0 <= start and 0 <= end <= total and total >= 1):
        raise ValueError(f"need 0 <= start, 0 <= end <= total, total >= 1; got {start, end, total}")
    start = min(start, end)
    i = torch.arange(total, dtype=torch.float64)
    if schedule == "ones":
        w = torch.ones(total, dtype=torch.float64)
    elif schedule == "zeros":
        w = (i < start).to(torch.float64)
    else:
        w = torch.clamp((start - 1 - i) / (end - start + 1) + 1, 0, 1)
        if schedule == "exp":
            w = w * torch.expm1(w) / (math.e - 1)
    return torch.where(i >= end, torch.zeros_like(w), w).to(torch.float32)


def guidance_weight(sigma: float, max_guidance_weight: float = 5.0) -> float:
    """min(beta, (1-t)/t * (t^2 + (1-t)^2) / (1-t)^2) with t = 1 - sigma; beta where not finite."""
    t = 1.0 - float(sigma)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r2 = np.float64(t**2 + (1 - t) ** 2) / np.float64((1 - t) ** 2)
        c = np.float64(1 - t) / np.float64(t)
        g = c * inv_r2
    if not np.isfinite(g):
        return float(max_guidance_weight)
    return float(min(g, max_guidance_weight))


def _schedule(sigmas, num_steps: int | None) -> torch.Tensor:
    if sigmas is None:
        if num_steps is None:
            raise ValueError("give num_steps or sigmas")
        return sigma_schedule(num_steps)
    sig = torch.as_tensor(sigmas, dtype=torch.float32)
    if sig.dim() != 1 or len(sig) < 2 or float(sig[0]) != 1.0 or float(sig[-1]) != 0.0:
        raise ValueError("sigmas must be a 1-D schedule from 1 (noise) down to 0 (data)")
    if not bool((sig[1:] < sig[:-1]).all()):
        raise ValueError("sigmas must decrease strictly")
    if num_steps is not None and num_steps != len(sig) - 1:
        raise ValueError(f"num_steps {num_steps} does not match {len(sig) - 1} steps in sigmas")
    return sig


def _prev(prev_chunk: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    y = torch.as_tensor(prev_chunk, dtype=noise.dtype, device=noise.device)
    if y.dim() == noise.dim() - 1:
        y = y.expand_as(noise)
    if y.shape != noise.shape:
        raise ValueError(
            f"prev_chunk {tuple(y.shape)} must match the chunk {tuple(noise.shape)} "
            "(the previous chunk shifted by the executed actions, padded to the horizon)"
        )
    return y


def guided_step_velocity(
    velocity_fn: Callable,
    x: torch.Tensor,
    sigma: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    max_guidance_weight: float = 5.0,
    guidance: str = "vjp",
) -> torch.Tensor:
    """The guided velocity ``u - g (d x0/d x)^T [(y - x0) w]`` at one step (detached); with
    ``guidance="identity"`` the Jacobian is taken as the identity, ``u - g (y - x0) w``: one
    forward without autograd, no backward pass."""
    g = guidance_weight(float(sigma), max_guidance_weight)
    wv = weights.view(*([1] * (x.dim() - 2)), -1, 1)
    if check_guidance(guidance) == "identity":
        with torch.no_grad():
            u = velocity_fn(x.detach(), sigma)
            return (u - g * (y - (x - sigma * u)) * wv).detach()
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        u = velocity_fn(xg, sigma)
        x0 = xg - sigma * u
        err = (y - x0) * wv
        (corr,) = torch.autograd.grad(x0, xg, grad_outputs=err.detach())
    return (u - g * corr).detach()


def guided_denoise(
    velocity_fn: Callable,
    noise: torch.Tensor,
    prev_chunk: torch.Tensor,
    *,
    inference_delay: int,
    prefix_end: int,
    num_steps: int | None = None,
    schedule: str = "exp",
    max_guidance_weight: float = 5.0,
    sigmas=None,
    guidance: str = "vjp",
) -> torch.Tensor:
    """Sample a chunk (..., H, A) from ``noise`` with RTC guidance towards ``prev_chunk``.

    ``velocity_fn(x, sigma)`` returns the velocity u (sigma 1 = noise, 0 = data, target eps - x);
    ``prev_chunk`` is the previous chunk shifted by the actions executed since it was sampled,
    padded to H (the padding gets weight 0 when ``prefix_end`` stops before it);
    ``inference_delay`` = d actions are frozen, the weights decay until ``prefix_end`` = H - s.
    ``sigmas`` is the decreasing schedule from 1 to 0 (default: ``sigma_schedule(num_steps)``,
    the model's own). ``guidance``: ``vjp`` (the true vector-Jacobian product) or ``identity``
    (stop-gradient; ``guided_step_velocity``).
    """
    check_guidance(guidance)
    if max_guidance_weight <= 0:
        raise ValueError(f"max_guidance_weight must be > 0, got {max_guidance_weight}")
    sig = _schedule(sigmas, num_steps).to(noise.device, noise.dtype)
    y = _prev(prev_chunk, noise)
    w = prefix_weights(inference_delay, prefix_end, noise.shape[-2], schedule).to(noise)
    x = noise
    for i in range(len(sig) - 1):
        u = guided_step_velocity(velocity_fn, x, sig[i], y, w, max_guidance_weight, guidance)
        x = x + (sig[i + 1] - sig[i]) * u
    return x


def hard_masked_denoise(
    velocity_fn: Callable,
    noise: torch.Tensor,
    prev_chunk: torch.Tensor,
    *,
    inference_delay: int,
    num_steps: int | None = None,
    sigmas=None,
) -> torch.Tensor:
    """Baseline: after every Euler step the first ``inference_delay`` actions are overwritten
    with the previous chunk noised to the new sigma (``(1 - s) y + s eps``); they end equal to y."""
    sig = _schedule(sigmas, num_steps).to(noise.device, noise.dtype)
    y = _prev(prev_chunk, noise)
    d = int(inference_delay)
    x = noise
    with torch.no_grad():
        for i in range(len(sig) - 1):
            x = x + (sig[i + 1] - sig[i]) * velocity_fn(x, sig[i])
            s = sig[i + 1]
            x[..., :d, :] = (1 - s) * y[..., :d, :] + s * noise[..., :d, :]
    return x


def naive_denoise(velocity_fn: Callable, noise: torch.Tensor, *, num_steps=None, sigmas=None):
    """Plain Euler sampling (the new chunk ignores the previous one)."""
    sig = _schedule(sigmas, num_steps).to(noise.device, noise.dtype)
    x = noise
    with torch.no_grad():
        for i in range(len(sig) - 1):
            x = x + (sig[i + 1] - sig[i]) * velocity_fn(x, sig[i])
    return x


def blend_weights(overlap: int = 4, max_weight: float = 0.5) -> np.ndarray:
    """The paper's merge weights on the old chunk: gamma_i = max_weight (1 - i / overlap)."""
    if overlap < 0 or not 0 <= max_weight <= 1:
        raise ValueError(f"need overlap >= 0 and 0 <= max_weight <= 1, got {overlap, max_weight}")
    return max_weight * (1 - np.arange(overlap) / max(overlap, 1))


def blend_chunks(
    old: np.ndarray, new: np.ndarray, overlap: int = 4, max_weight: float = 0.5
) -> np.ndarray:
    """Blend the old chunk's remaining actions (n_old, A) into the head of the new one (H, A):
    ``a_i = gamma_i old_i + (1 - gamma_i) new_i`` for i < min(overlap, n_old)."""
    out = np.array(new, dtype=np.float64, copy=True)
    old = np.asarray(old, dtype=np.float64)
    g = blend_weights(overlap, max_weight)
    n = min(len(g), len(old), len(out))
    out[:n] = g[:n, None] * old[:n] + (1 - g[:n, None]) * out[:n]
    return out
