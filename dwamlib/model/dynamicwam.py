"""The coupled world-action predictor F(Z^sv, A^sa; C) (paper "World-Action Backbone").

Inputs: the condition latents VAE([R_1..R_K, O_t]) (clean, timestep 0), the noisy future latents
(timestep s_v), the text tokens, the state, the noisy 16-step action chunk (timestep s_a) and the
K kinematic descriptors with their masks. Outputs: flow-matching velocities for the future latents
and the actions. Every layer pairs a video block with an action block through joint attention.

Action stream, in order: 1 state token, H action tokens, K kinematic tokens (variants that use
them), R registers. The action decoder reads only the state and action positions; kinematic and
register tokens act through attention alone.

Inference (``predict``): 10 Euler steps on the actions; full video forwards at the first
``cached_video_steps`` steps (paper: {0, 1}), whose last one leaves the per-layer video keys and
values in a cache; afterwards only the action stream runs, attending to the cached video keys and
values (paper: about 550 ms -> 173.7 ms per query). ``cache=False`` is the uncached reference of
the same procedure: it recomputes that video forward at every later step. ``action_field`` exposes
the same procedure as a velocity field ``u(a, sigma)`` for other samplers (real-time chunking).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwamlib.model.blocks import ActionBlock, TimeEmbedding, VideoBlock, joint_attention
from dwamlib.model.config import ModelConfig
from dwamlib.model.flow_matching import add_noise, sample_sigmas, sigma_schedule, velocity_target
from dwamlib.model.rope import rope_angles


@dataclass
class WAMInputs:
    """Conditioning of one query (tensors on the model's device).

    cond_latents (B, C, Fc, h, w); text (B, Lt, text_dim); text_mask (B, Lt) bool;
    state (B, S) normalised; features (B, K, 12) standardised; interval_valid and
    acceleration_valid (B, K) bool.
    """

    cond_latents: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    state: torch.Tensor
    features: torch.Tensor
    interval_valid: torch.Tensor
    acceleration_valid: torch.Tensor

    @property
    def batch(self) -> int:
        return self.cond_latents.shape[0]


@dataclass
class WAMOutput:
    u_video: torch.Tensor | None  # (B, C, Ff, h, w)
    u_action: torch.Tensor  # (B, H, A)
    video_kv: list | None = None  # per layer (k, v) of the video stream
    qk: list | None = None  # per layer (q of the action stream, k of the video stream)


# ---------------------------------------------------------------------------------------------


class VideoExpert(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, c = cfg.video_dim, cfg.latent_channels
        self.patch_embed = nn.Conv3d(c, d, kernel_size=cfg.patch, stride=cfg.patch)
        self.text_embedding = nn.Sequential(
            nn.Linear(cfg.text_dim, d), nn.GELU(approximate="tanh"), nn.Linear(d, d)
        )
        self.time = TimeEmbedding(d)
        self.blocks = nn.ModuleList(
            VideoBlock(d, cfg.video_ffn, cfg.heads, cfg.attn_dim) for _ in range(cfg.video_layers)
        )
        self.head_norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.head_modulation = nn.Parameter(torch.randn(1, 2, d) / d**0.5)
        self.head = nn.Linear(d, c * cfg.patch[0] * cfg.patch[1] * cfg.patch[2])
        nn.init.zeros_(self.head.weight)  # zero-initialised output head (DiT/Wan)
        nn.init.zeros_(self.head.bias)

    def tokens(self, latents: torch.Tensor) -> torch.Tensor:
        """(B, C, F, h, w) -> (B, F * h' * w', d), t-major."""
        return self.patch_embed(latents).flatten(2).transpose(1, 2)

    def decode(self, x: torch.Tensor, e: torch.Tensor, frames: int) -> torch.Tensor:
        """Hidden states of the future tokens -> velocity (B, C, F, h, w)."""
        cfg = self.cfg
        shift, scale = (self.head_modulation[:, None] + e[:, :, None]).unbind(dim=2)
        out = self.head(self.head_norm(x) * (1 + scale) + shift)  # (B, L, C * pt * ph * pw)
        b = x.shape[0]
        pt, ph, pw = cfg.patch
        hh, ww = cfg.latent_grid[0] // ph, cfg.latent_grid[1] // pw
        out = out.view(b, frames, hh, ww, cfg.latent_channels, pt, ph, pw)
        out = out.permute(0, 4, 1, 5, 2, 6, 3, 7)
        return out.reshape(b, cfg.latent_channels, frames * pt, hh * ph, ww * pw)


def video_forward(
    expert: VideoExpert,
    cond: torch.Tensor,
    future: torch.Tensor,
    sigma_v: torch.Tensor,
    text: torch.Tensor,
    text_mask: torch.Tensor | None,
    return_hidden: bool = False,
):
    """The video expert on its own (self-attention over video tokens only): the teacher of
    Stage 0b and the student of Stage 1. Returns (u_video, hidden states after each block)."""
    cfg = expert.cfg
    fc, ff = cond.shape[2], future.shape[2]
    xv = torch.cat([expert.tokens(cond), expert.tokens(future)], dim=1)
    lc = xv.shape[1] - ff * cfg.tokens_per_latent_frame
    sig = torch.cat(
        [
            torch.zeros(xv.shape[0], lc, device=xv.device, dtype=sigma_v.dtype),
            sigma_v[:, None].expand(-1, xv.shape[1] - lc),
        ],
        dim=1,
    )
    ev, ev6 = expert.time(sig)
    ph, pw = cfg.patch[1:]
    grid = (fc + ff, cfg.latent_grid[0] // ph, cfg.latent_grid[1] // pw)
    angles = rope_angles(grid, cfg.head_dim).to(xv.device)
    context = expert.text_embedding(text)
    hidden = []
    for blk in expert.blocks:
        pv = blk.pre_attention(xv, ev6, angles)
        att = torch.nn.functional.scaled_dot_product_attention(pv.q, pv.k, pv.v)
        xv = blk.post_attention(xv, att, pv, context, text_mask)
        if return_hidden:
            hidden.append(xv)
    return expert.decode(xv[:, lc:], ev[:, lc:], ff), hidden


class KinematicTokens(nn.Module):
    """Kinematic token = MLP(standardised m_k) + interval-position embedding (+ type embedding,
    added by the action expert); learned embeddings stand in for invalid intervals (the whole MLP
    output) and for invalid accelerations (added, with the acceleration inputs zeroed)."""

    def __init__(self, cfg: ModelConfig, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(cfg.descriptor_size, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim)
        )
        self.position = nn.Parameter(torch.randn(cfg.history_count, dim) * 0.02)
        self.invalid_interval = nn.Parameter(torch.randn(dim) * 0.02)
        self.invalid_acceleration = nn.Parameter(torch.randn(dim) * 0.02)

    def forward(self, features, interval_valid, acceleration_valid) -> torch.Tensor:
        acc_ok = (acceleration_valid & interval_valid)[..., None]
        f = features.clone()
        f[..., 9:12] = torch.where(acc_ok, f[..., 9:12], torch.zeros_like(f[..., 9:12]))
        f = torch.where(interval_valid[..., None], f, torch.zeros_like(f))
        tok = self.mlp(f)
        tok = torch.where(interval_valid[..., None], tok, self.invalid_interval.expand_as(tok))
        tok = tok + torch.where(
            interval_valid[..., None] & ~acc_ok,
            self.invalid_acceleration.expand_as(tok),
            torch.zeros_like(tok),
        )
        return tok + self.position


class ActionExpert(nn.Module):
    STATE, ACTION, KINEMATIC, REGISTER = range(4)

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.action_dim
        self.state_in = nn.Linear(cfg.state_size, d)
        self.action_in = nn.Linear(cfg.action_size, d)
        self.action_position = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.kinematic = KinematicTokens(cfg, d) if cfg.uses_kinematic_tokens else None
        self.registers = nn.Parameter(torch.randn(max(cfg.registers, 1), d) * 0.02)
        self.type_embedding = nn.Parameter(torch.randn(4, d) * 0.02)
        self.time = TimeEmbedding(d)
        self.blocks = nn.ModuleList(
            ActionBlock(d, cfg.action_ffn, cfg.heads, cfg.attn_dim)
            for _ in range(cfg.action_layers)
        )
        self.head_norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.head_modulation = nn.Parameter(torch.randn(1, 2, d) / d**0.5)
        self.state_readout = nn.Linear(d, d)
        self.head = nn.Linear(d, cfg.action_size)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def context(self, x: WAMInputs) -> dict[str, torch.Tensor]:
        """The tokens that do not change while the actions are denoised (state, kinematic,
        registers) with their timestep-0 embeddings; computed once per query."""
        cfg, b = self.cfg, x.state.shape[0]
        t = self.type_embedding
        head = self.state_in(x.state)[:, None] + t[self.STATE]
        tail = []
        if self.kinematic is not None:
            tail.append(
                self.kinematic(x.features, x.interval_valid, x.acceleration_valid)
                + t[self.KINEMATIC]
            )
        if cfg.registers:
            tail.append(self.registers[None].expand(b, -1, -1) + t[self.REGISTER])
        tail = torch.cat(tail, dim=1) if tail else head[:, :0]
        zero = torch.zeros(b, 1, device=head.device, dtype=head.dtype)
        e0, e06 = self.time(zero)
        return {"head": head, "tail": tail, "e0": e0, "e06": e06}

    def embed(
        self, x: WAMInputs, actions: torch.Tensor, sigma_a: torch.Tensor, ctx: dict | None = None
    ):
        """Token sequence (B, La, d) and its time embeddings e (B, La, d), e6 (B, La, 6, d)."""
        cfg = self.cfg
        ctx = ctx or self.context(x)
        acts = self.action_in(actions) + self.action_position + self.type_embedding[self.ACTION]
        tokens = torch.cat([ctx["head"], acts, ctx["tail"]], dim=1)
        ea, ea6 = self.time(sigma_a[:, None].to(acts.dtype))  # (B, 1, d): one sigma per chunk
        n_tail = ctx["tail"].shape[1]
        e = torch.cat(
            [ctx["e0"], ea.expand(-1, cfg.chunk, -1), ctx["e0"].expand(-1, n_tail, -1)], dim=1
        )
        e6 = torch.cat(
            [ctx["e06"], ea6.expand(-1, cfg.chunk, -1, -1), ctx["e06"].expand(-1, n_tail, -1, -1)],
            dim=1,
        )
        return tokens, e, e6

    def decode(self, h: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Only the state and action positions of the last hidden states are read."""
        n = 1 + self.cfg.chunk
        h, e = h[:, :n], e[:, :n]
        shift, scale = (self.head_modulation[:, None] + e[:, :, None]).unbind(dim=2)
        z = self.head_norm(h) * (1 + scale) + shift
        return self.head(z[:, 1:] + self.state_readout(z[:, :1]))


class DynamicWAM(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.video = VideoExpert(cfg)
        self.action = ActionExpert(cfg)

    # ----------------------------------------------------------------------------------------
    def _video_grid(self, frames: int) -> tuple[int, int, int]:
        ph, pw = self.cfg.patch[1:]
        return frames, self.cfg.latent_grid[0] // ph, self.cfg.latent_grid[1] // pw

    def forward(
        self,
        x: WAMInputs,
        future: torch.Tensor | None,
        sigma_v: torch.Tensor | None,
        actions: torch.Tensor,
        sigma_a: torch.Tensor,
        *,
        cached_kv: list | None = None,
        return_kv: bool = False,
        return_qk: bool = False,
        action_context: dict | None = None,
    ) -> WAMOutput:
        """Velocities for the noisy future latents (B, C, Ff, h, w) and actions (B, H, A).

        With ``cached_kv`` the video stream is not run: the action stream attends to the cached
        per-layer video keys and values and ``u_video`` is None.
        """
        xa, ea, ea6 = self.action.embed(x, actions, sigma_a, action_context)
        run_video = cached_kv is None
        if run_video:
            fc, ff = x.cond_latents.shape[2], future.shape[2]
            xv = torch.cat([self.video.tokens(x.cond_latents), self.video.tokens(future)], dim=1)
            lc = xv.shape[1] - ff * self.cfg.tokens_per_latent_frame
            sig_v = torch.cat(
                [
                    torch.zeros(xv.shape[0], lc, device=xv.device, dtype=sigma_v.dtype),
                    sigma_v[:, None].expand(-1, xv.shape[1] - lc),
                ],
                dim=1,
            )
            ev, ev6 = self.video.time(sig_v)
            angles = rope_angles(self._video_grid(fc + ff), self.cfg.head_dim).to(xv.device)
            context = self.video.text_embedding(x.text)
        kv, qk = [], []
        for i, (vb, ab) in enumerate(zip(self.video.blocks, self.action.blocks, strict=True)):
            pa = ab.pre_attention(xa, ea6)
            if run_video:
                pv = vb.pre_attention(xv, ev6, angles)
                ov, oa = joint_attention(pv, pa)
                if return_kv:
                    kv.append((pv.k, pv.v))
                if return_qk:
                    qk.append((pa.q, pv.k))
                xv = vb.post_attention(xv, ov, pv, context, x.text_mask)
            else:
                _, oa = joint_attention(None, pa, cached_kv[i])
                if return_qk:
                    qk.append((pa.q, cached_kv[i][0]))
            xa = ab.post_attention(xa, oa, pa)
        u_a = self.action.decode(xa, ea)
        u_v = None
        if run_video:
            u_v = self.video.decode(xv[:, lc:], ev[:, lc:], ff)
        return WAMOutput(u_v, u_a, kv if return_kv else None, qk if return_qk else None)

    # ----------------------------------------------------------------------------------------
    def loss(
        self,
        x: WAMInputs,
        future_latents: torch.Tensor,
        actions: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        lambda_v: float = 1.0,
        generator: torch.Generator | None = None,
        noise: tuple[torch.Tensor, ...] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Joint flow-matching loss L_a + lambda_v L_v with independent noise levels.

        ``noise`` = (s_v (B,), s_a (B,), eps_v, eps_a), e.g. a slice of ``draw_noise`` for the
        global batch; by default it is drawn from ``generator``.
        """
        if noise is None:
            noise = draw_noise(self.cfg, actions.shape[0], generator)
        dev = actions.device
        s_v, s_a, eps_v, eps_a = (n.to(dev) for n in noise)
        out = self(
            x, add_noise(future_latents, eps_v, s_v), s_v, add_noise(actions, eps_a, s_a), s_a
        )
        err_a = (out.u_action - velocity_target(actions, eps_a)).pow(2).mean(-1)  # (B, H)
        if action_mask is not None:
            # the mean over each sample's valid actions, then over samples: every sample weighs
            # the same, so equal shares of a batch on several processes average exactly
            m = action_mask.to(err_a.dtype)
            l_a = ((err_a * m).sum(-1) / m.sum(-1).clamp_min(1.0)).mean()
        else:
            l_a = err_a.mean()
        l_v = (out.u_video - velocity_target(future_latents, eps_v)).pow(2).mean()
        return {"loss": l_a + lambda_v * l_v, "action": l_a, "video": l_v}

    # ----------------------------------------------------------------------------------------
    def action_field(
        self,
        x: WAMInputs,
        num_steps: int | None = None,
        cache: bool = True,
        video_noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        video_every_step: bool = False,
    ) -> ActionField:
        """The action velocity field of one query, ``field(a, sigma) -> u``, for a sampler
        (``predict``, or ``dwamlib.rtc.guided_denoise``) that walks ``field.sigmas``."""
        cfg = self.cfg
        if video_noise is None:
            shape = (x.batch, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
            video_noise = torch.randn(shape, generator=generator)
        return ActionField(
            self, x, num_steps or cfg.sampling_steps, video_noise, cache, video_every_step
        )

    @torch.no_grad()
    def predict(
        self,
        x: WAMInputs,
        num_steps: int | None = None,
        cache: bool = True,
        noise: tuple[torch.Tensor, torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
        return_video: bool = False,
        video_every_step: bool = False,
    ):
        """Sample an action chunk (B, H, A); with ``return_video`` also the future latents
        estimated at the last full video step (B, C, Ff, h, w).

        ``video_every_step=True`` runs the full joint forward at every step (no caching, the
        video denoised alongside): the slow baseline that the cache is measured against.
        """
        cfg = self.cfg
        if noise is None:
            shape_v = (x.batch, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
            noise = (
                torch.randn(shape_v, generator=generator),
                torch.randn(x.batch, cfg.chunk, cfg.action_size, generator=generator),
            )
        field = self.action_field(x, num_steps, cache, noise[0], video_every_step=video_every_step)
        a, sig = noise[1].to(field.device, field.dtype), field.sigmas
        for i in range(field.num_steps):
            a = a + (sig[i + 1] - sig[i]) * field(a, sig[i])
        return (a, field.video_estimate) if return_video else a


class ActionField:
    """``u = field(a, sigma)``: the action velocity of one query at a step of ``sigmas``.

    The first ``cached_video_steps`` steps run the joint forward, denoising the future latents
    alongside (their state advances one Euler step per call of the next step); the last of them
    leaves the video keys and values in a cache that every later step attends to. Calls must visit
    the steps in order, each step any number of times (a guided sampler evaluates the field under
    autograd; the video state and cache it keeps are detached). Gradients flow from ``u`` to
    ``a`` only.
    """

    def __init__(self, model, x, num_steps, video_noise, cache=True, video_every_step=False):
        cfg = model.cfg
        self.model, self.x, self.cache = model, x, cache
        self.num_steps = num_steps
        self.full_steps = (
            num_steps if video_every_step else max(1, min(cfg.cached_video_steps, num_steps))
        )
        self.device, self.dtype = x.cond_latents.device, x.cond_latents.dtype
        self.sigmas = sigma_schedule(num_steps, cfg.shift, cfg.train_timesteps).to(
            self.device, self.dtype
        )
        self._z = {0: video_noise.to(self.device, self.dtype)}
        self._kv, self._last_full = None, None
        self.video_estimate = None
        self._ctx = model.action.context(x)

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
        sb = s.expand(x.batch)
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


def draw_noise(
    cfg: ModelConfig,
    b: int,
    generator: torch.Generator | None = None,
    future_frames: int | None = None,
) -> tuple[torch.Tensor, ...]:
    """(s_v, s_a, eps_v, eps_a) for a batch of b: shifted discrete noise levels and noise."""
    ff = future_frames or cfg.future_latent_frames
    s_v = sample_sigmas(b, cfg.shift, cfg.train_timesteps, generator)
    s_a = sample_sigmas(b, cfg.shift, cfg.train_timesteps, generator)
    eps_v = torch.randn(b, cfg.latent_channels, ff, *cfg.latent_grid, generator=generator)
    eps_a = torch.randn(b, cfg.chunk, cfg.action_size, generator=generator)
    return s_v, s_a, eps_v, eps_a


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Parameters by part: video expert, action expert (kinematic module included), kinematic
    module alone, and the total."""

    def count(m):
        return sum(p.numel() for p in m.parameters()) if m is not None else 0

    if isinstance(model, DynamicWAM):
        out = {
            "video_expert": count(model.video),
            "action_expert": count(model.action),
            "kinematic_module": count(model.action.kinematic),
        }
        out["total"] = out["video_expert"] + out["action_expert"]
        blocks = model.video.blocks
        out["video_block"] = count(blocks[0]) if len(blocks) else 0
        return out
    return {"total": count(model)}
