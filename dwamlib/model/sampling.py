"""Sampling an action chunk from the coupled model (paper "Inference").

``SamplerConfig`` holds the settings (the policy's, ``Policy.sampler``, saved with its weights);
10 Euler steps on the actions from sigma = 1 to 0 (the shifted schedule). The first
``cached_video_steps`` steps (paper: {0, 1}) run the full joint forward, denoising the future
latents alongside; the last of them leaves the per-layer video keys and values in a cache, and
every later step runs the action stream alone, attending to the cached keys and values (paper:
about 550 ms -> 173.7 ms per query). ``cache=False`` is the uncached reference of the same
procedure: it recomputes that video forward at every later step. ``video_every_step=True`` runs
the full joint forward at every step: the slow baseline the cache is measured against.

``ActionField`` exposes the procedure as a velocity field ``u(a, sigma)`` for other samplers
(real-time chunking, ``dwamlib.rtc``); ``predict`` walks it with Euler steps; ``sample`` also
returns the future latents the video expert imagined.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dwamlib.model.flow_matching import sigma_schedule
from dwamlib.model.inputs import WAMInputs


@dataclass(frozen=True)
class SamplerConfig:
    """How a chunk is sampled: ``sampling_steps`` Euler steps (the paper's 10), the first
    ``cached_video_steps`` of them with the full joint forward (the paper's {0, 1}) and the rest
    on the cached video keys and values, from initial action noise N(0, ``action_noise_scale``^2)
    (1: the paper's N(0, I); 0: the flow's deterministic path from the origin, a sampling
    temperature the recipe chooses on validation seeds; training always draws N(0, I)). The
    sigma schedule's shift is the model's (``ModelConfig.shift``), as in training."""

    sampling_steps: int = 10
    cached_video_steps: int = 2
    action_noise_scale: float = 1.0

    def __post_init__(self):
        n = self.sampling_steps
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"SamplerConfig.sampling_steps must be an integer >= 1, got {n!r}")
        k = self.cached_video_steps
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= n:
            raise ValueError(
                f"SamplerConfig.cached_video_steps must lie in [0, sampling_steps={n}], got {k!r}"
            )
        a = self.action_noise_scale
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not (a >= 0):
            raise ValueError(f"SamplerConfig.action_noise_scale must be a number >= 0, got {a!r}")


@dataclass
class Prediction:
    actions: torch.Tensor  # (B, H, A), normalised
    video: torch.Tensor | None  # (B, C, Ff, h, w): the future latents at the last full step


class ActionField:
    """``u = field(a, sigma)``: the action velocity of one query at a step of ``sigmas``.

    The first ``full_steps`` steps run the joint forward, denoising the future latents alongside
    (their state advances one Euler step per call of the next step); the last of them leaves the
    video keys and values in a cache that every later step attends to. Calls must visit the steps
    in order, each step any number of times (a guided sampler evaluates the field under autograd;
    the video state and cache it keeps are detached). Gradients flow from ``u`` to ``a`` only.
    """

    def __init__(
        self,
        model,
        x: WAMInputs,
        num_steps,
        video_noise,
        cache=True,
        video_every_step=False,
        token_target: torch.Tensor | None = None,
        cached_video_steps: int = 2,
    ):
        cfg = model.cfg
        self.model, self.x, self.cache = model, x, cache
        self.num_steps = num_steps
        self.full_steps = (
            num_steps if video_every_step else max(1, min(cached_video_steps, num_steps))
        )
        self.device, self.dtype = x.cond_latents.device, x.cond_latents.dtype
        self.sigmas = sigma_schedule(num_steps, cfg.shift, cfg.train_timesteps).to(
            self.device, self.dtype
        )  # (num_steps + 1,) from 1 to 0
        self._z = {0: video_noise.to(self.device, self.dtype)}  # step -> future latents
        self._kv, self._last_full = None, None
        self.video_estimate = None  # (B, C, Ff, h, w): x0 of the future at the last full step
        self._ctx = model.action.context(x, token_target)  # token_target: the token reads it

    def step_index(self, sigma) -> int:
        i = int(torch.argmin((self.sigmas[:-1] - sigma).abs()))
        if abs(float(self.sigmas[i]) - float(sigma)) > 1e-6:
            raise ValueError(
                f"sigma {float(sigma):.6g} is not a step of this field's schedule "
                f"{[round(float(v), 6) for v in self.sigmas[:-1]]}"
            )
        return i

    def __call__(self, a: torch.Tensor, sigma) -> torch.Tensor:
        m, x, i = self.model, self.x, self.step_index(sigma)
        s = self.sigmas[i]
        sb = s.expand(x.batch)  # (B,)
        if i < self.full_steps:
            if i not in self._z:
                raise RuntimeError(f"step {i} called before step {i - 1}: visit steps in order")
            z = self._z[i]
            keep = self.cache and i == self.full_steps - 1
            out = m(x, z, sb, a, sb, return_kv=keep, action_context=self._ctx)
            u_v = out.u_video.detach()
            self.video_estimate = z - s * u_v
            self._last_full = (z, sb, a.detach())
            self._z[i + 1] = z + (self.sigmas[i + 1] - s) * u_v
            if keep:
                self._kv = [(k.detach(), v.detach()) for k, v in out.video_kv]
            return out.u_action
        if self._last_full is None:
            raise RuntimeError("the full video steps must run before the cached ones")
        if self.cache:
            kv = self._kv
        else:  # the reference: recompute the last full video forward for its keys and values
            zr, sr, ar = self._last_full
            with torch.no_grad():
                kv = m(x, zr, sr, ar, sr, return_kv=True).video_kv
        return m(x, None, None, a, sb, cached_kv=kv, action_context=self._ctx).u_action


def draw_action_noise(
    cfg, batch: int, generator: torch.Generator | None = None, scale: float = 1.0
) -> torch.Tensor:
    """Initial noise of an action chunk (B, H, A): N(0, I) scaled by ``scale``
    (``SamplerConfig.action_noise_scale``; the same draw from ``generator`` whatever the
    scale)."""
    eps = torch.randn(batch, cfg.chunk, cfg.action_size, generator=generator)
    return eps * scale if scale != 1.0 else eps


def draw_video_noise(cfg, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Initial noise of the future latents (B, C, Ff, h, w)."""
    shape = (batch, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
    return torch.randn(shape, generator=generator)


def action_field(
    model,
    x: WAMInputs,
    num_steps: int | None = None,
    cache: bool = True,
    video_noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    video_every_step: bool = False,
    token_target: torch.Tensor | None = None,
    sampler: SamplerConfig | None = None,
) -> ActionField:
    """The action velocity field of one query, ``field(a, sigma) -> u``, for a sampler
    (``predict``, or ``dwamlib.rtc.guided_denoise``) that walks ``field.sigmas``.
    ``token_target`` (B, 6, standardised): what the state token of a policy with an estimator
    reads instead of its estimate (``ActionExpert.context``; a diagnostic, e.g. the recorded
    true target)."""
    cfg, sampler = model.cfg, sampler or SamplerConfig()
    z0 = video_noise if video_noise is not None else draw_video_noise(cfg, x.batch, generator)
    steps = num_steps or sampler.sampling_steps
    return ActionField(
        model, x, steps, z0, cache, video_every_step, token_target, sampler.cached_video_steps
    )


@torch.no_grad()
def sample(
    model,
    x: WAMInputs,
    num_steps: int | None = None,
    cache: bool = True,
    noise: tuple[torch.Tensor, torch.Tensor] | None = None,
    generator: torch.Generator | None = None,
    video_every_step: bool = False,
    token_target: torch.Tensor | None = None,
    sampler: SamplerConfig | None = None,
) -> Prediction:
    """An action chunk and the imagined future latents: Euler steps along ``action_field``.
    ``noise`` = (video noise (B, C, Ff, h, w), action noise (B, H, A)); by default drawn from
    ``generator``; ``token_target`` and ``sampler`` (default ``SamplerConfig()``) as for
    ``action_field``."""
    cfg, sampler = model.cfg, sampler or SamplerConfig()
    if noise is not None and noise[1].shape[0] != x.batch:
        raise ValueError(f"the action noise has {noise[1].shape[0]} rows, the queries {x.batch}")
    if noise is None:
        noise = (
            draw_video_noise(cfg, x.batch, generator),
            draw_action_noise(cfg, x.batch, generator, sampler.action_noise_scale),
        )
    field = action_field(
        model,
        x,
        num_steps,
        cache,
        noise[0],
        video_every_step=video_every_step,
        token_target=token_target,
        sampler=sampler,
    )
    a, sig = noise[1].to(field.device, field.dtype), field.sigmas  # a: (B, H, A)
    for i in range(field.num_steps):
        a = a + (sig[i + 1] - sig[i]) * field(a, sig[i])
    return Prediction(a, field.video_estimate)


def predict(model, x: WAMInputs, num_steps: int | None = None, cache: bool = True, **kw):
    """An action chunk (B, H, A) (``sample`` without the imagined future)."""
    return sample(model, x, num_steps, cache, **kw).actions
