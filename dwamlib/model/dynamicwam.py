"""The coupled world-action predictor F(Z^sv, A^sa; C) (paper "World-Action Backbone").

Inputs: the condition latents VAE([R_1..R_K, O_t]) (clean, timestep 0), the noisy future latents
(timestep s_v), the text tokens, the state, the noisy 16-step action chunk (timestep s_a) and the
K kinematic descriptors with their masks. Outputs: flow-matching velocities for the future latents
and the actions. Every layer pairs a video block with an action block through joint attention.

Action stream, in order: 1 state token, H action tokens, K kinematic tokens (variants that use
them), R registers. The action decoder reads only the state and action positions; kinematic and
register tokens act through attention alone.

Read top to bottom: the contracts (``WAMOutput``, ``ActionContext``, ``VideoTokens``; the inputs
``WAMInputs`` are in ``dwamlib.model.inputs``), the two experts, the coupled model with its loss,
the video expert alone (distillation). Sampling (10 Euler steps with the video cache,
``ActionField``) is in ``dwamlib.model.sampling``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dwamlib.model.blocks import ActionBlock, TimeEmbedding, VideoBlock, joint_attention
from dwamlib.model.config import ESTIMATE_FIELDS, ModelConfig, pixel_fold
from dwamlib.model.flow_matching import add_noise, sample_sigmas, velocity_target
from dwamlib.model.inputs import WAMInputs
from dwamlib.model.rope import rope_angles
from dwamlib.model.sampling import action_field, predict
from dwamlib.motion.descriptors import ACCELERATION_DIMS


@dataclass
class WAMOutput:
    u_video: torch.Tensor | None  # (B, C, Ff, h, w); None when the video stream was cached
    u_action: torch.Tensor  # (B, H, A)
    video_kv: list | None = None  # per layer (k, v) of the video stream, each (B, nh, Lv, hd)
    qk: list | None = None  # per layer (q of the action stream, k of the video stream)
    estimate: torch.Tensor | None = None  # (B, 6): the target estimator's, if any


@dataclass
class ActionContext:
    """The action-stream tokens that do not change while the actions are denoised, computed once
    per query: the state token (B, 1, d), the kinematic and register tokens (B, Lt, d) and the
    timestep-0 embeddings e0 (B, 1, d), e06 (B, 1, 6, d)."""

    head: torch.Tensor
    tail: torch.Tensor
    e0: torch.Tensor
    e06: torch.Tensor
    estimate: torch.Tensor | None = None  # (B, 6) the TargetEstimator's, if any


def masked_chunk_mean(err: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The mean of per-action errors ``err`` (B, H) over each sample's valid actions (``mask``
    (B, H); None: all), then over samples: every sample weighs the same, so equal shares of a
    batch on several processes average exactly."""
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype)
    return ((err * m).sum(-1) / m.sum(-1).clamp_min(1.0)).mean()


def _silent_head(cin: int, hidden: int, out: int) -> nn.Sequential:
    """An estimator branch's MLP whose output starts at zero (the branch starts silent)."""
    head = nn.Sequential(nn.Linear(cin, hidden), nn.GELU(), nn.Linear(hidden, out))
    nn.init.zeros_(head[-1].weight)
    nn.init.zeros_(head[-1].bias)
    return head


def kinematic_input(
    features: torch.Tensor, interval_valid: torch.Tensor, acceleration_valid: torch.Tensor
) -> torch.Tensor:
    """The descriptors as the estimator reads them: (B, K, 12) standardised features, zeroed
    where their interval is invalid (and the acceleration dims where it has no predecessor),
    with the two validity flags per interval -> (B, K (12 + 2)). The same masking as the
    kinematic tokens' (``KinematicTokens``), flattened for an MLP."""
    iv, av = interval_valid.to(torch.bool), (acceleration_valid & interval_valid).to(torch.bool)
    f = torch.where(iv[..., None], features, torch.zeros_like(features))
    acc = torch.zeros(f.shape[-1], dtype=torch.bool, device=f.device)
    acc[ACCELERATION_DIMS] = True
    f = torch.where(acc & ~av[..., None], torch.zeros_like(f), f)
    flags = torch.stack([iv, av], dim=-1).to(f)
    return torch.cat([f, flags], dim=-1).flatten(1)


class TargetEstimator(nn.Module):
    """Where the target is, relative to the grip point, and how it moves (``ESTIMATE_FIELDS``,
    standardised): a small CoordConv net on the current head frame's pixels (the pixel
    coordinates join the colour channels, so position is easy to read out) stacked with the K
    history frames that ``ModelConfig.estimator`` names, and an MLP that also reads the
    kinematic descriptors where the variant has kinematic tokens (``kinematic_input``): the
    renderings say where, the descriptors how fast. A deviation from the paper
    (docs/levers.md): the frozen VAE's latents localise the target worse than the pixels
    (``docs/lever_results/probe.json``), so the action expert's state token reads this estimate."""

    def __init__(self, cfg: ModelConfig, width: int = 64):
        super().__init__()
        # the current frame (and the K history frames: the variant's own, or the raw past head
        # frames with estimator "past") + 2 coordinates
        cin = 3 * (1 + cfg.estimator_history_frames) + 2
        self.pixel_net, flat = _pixel_trunk(cin, cfg.frame_size)
        self.kinematics_in = cfg.estimator_kinematics
        self.pixel_mlp = _silent_head(flat + self.kinematics_in, 4 * width, len(ESTIMATE_FIELDS))

    def forward(self, image: torch.Tensor, kinematics: torch.Tensor | None = None) -> torch.Tensor:
        """The estimate (B, 6) from the observation frame (B, 3, H, W; with K history frames
        (``estimator_history_frames``) (B, 3 (1 + K), H, W); ``ObservationEncoder.frame_image``)
        and, with ``estimator_kinematics``, the descriptors (B, K (12 + 2), ``kinematic_input``)."""
        if image is None:
            raise ValueError("the target estimator reads the frame's pixels: give image")
        n, _, ih, iw = image.shape
        ys = torch.linspace(-1, 1, ih, device=image.device, dtype=image.dtype)
        xs = torch.linspace(-1, 1, iw, device=image.device, dtype=image.dtype)
        grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"))[None].expand(n, -1, -1, -1)
        feat = self.pixel_net(torch.cat([image - 0.5, grid], dim=1))
        if self.kinematics_in:
            if kinematics is None or kinematics.shape[-1] != self.kinematics_in:
                got = None if kinematics is None else tuple(kinematics.shape)
                raise ValueError(
                    f"this target estimator reads the kinematic descriptors (B, "
                    f"{self.kinematics_in}) (kinematic_input), got {got}"
                )
            feat = torch.cat([feat, kinematics.to(feat)], dim=-1)
        return self.pixel_mlp(feat)


def _pixel_trunk(cin: int, size: tuple[int, int]) -> tuple[nn.Sequential, int]:
    """The estimator's convolutions on a (cin, H, W) input and their flattened output size: the
    shape of the lever study's probe regressor (docs/levers.md), three stride-2 convolutions and
    two more at 1/8 of the frame (a sub-pixel displacement between frames must survive); a
    frame of 128 px or more
    is first folded into 2 x 2 (4 x 4, ...) cells of pixels along channels (``pixel_fold``),
    losslessly, so the convolutions run on the grid of a 64 px frame: the finer view at little
    more cost."""
    fh, fw = size
    r = pixel_fold(size)
    fold = [nn.PixelUnshuffle(r)] if r > 1 else []
    net = nn.Sequential(
        *fold,
        nn.Conv2d(cin * r * r, 64, 3, 2, 1),
        nn.GELU(),
        nn.Conv2d(64, 64, 3, 2, 1),
        nn.GELU(),
        nn.Conv2d(64, 64, 3, 2, 1),
        nn.GELU(),
        nn.Conv2d(64, 128, 3, 1, 1),
        nn.GELU(),
        nn.Conv2d(128, 128, 3, 1, 1),
        nn.GELU(),
        nn.Flatten(),
    )
    fh, fw = -(-fh // r), -(-fw // r)
    for _ in range(3):  # three stride-2 convolutions
        fh, fw = (fh + 1) // 2, (fw + 1) // 2
    return net, 128 * fh * fw


@dataclass
class VideoTokens:
    """The embedded video stream of one forward: tokens (B, Lc + Lf, d) t-major with the
    condition first, their time embeddings e (B, L, d) and e6 (B, L, 6, d), the 3D RoPE angles,
    the embedded text (B, Lt, d), Lc and the number of future latent frames."""

    x: torch.Tensor
    e: torch.Tensor
    e6: torch.Tensor
    angles: torch.Tensor
    text: torch.Tensor
    n_cond: int
    future_frames: int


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

    def embed(
        self, cond: torch.Tensor, future: torch.Tensor, sigma_v: torch.Tensor, text: torch.Tensor
    ) -> VideoTokens:
        """Condition latents (B, C, Fc, h, w) at timestep 0 and noisy future latents
        (B, C, Ff, h, w) at ``sigma_v`` (B,) -> the video stream's tokens and embeddings."""
        cfg = self.cfg
        fc, ff = cond.shape[2], future.shape[2]
        x = torch.cat([self.tokens(cond), self.tokens(future)], dim=1)  # (B, Lc + Lf, d)
        n_cond = x.shape[1] - ff * cfg.tokens_per_latent_frame
        sig = torch.cat(  # (B, Lc + Lf): 0 on the condition, sigma_v on the future
            [
                torch.zeros(x.shape[0], n_cond, device=x.device, dtype=sigma_v.dtype),
                sigma_v[:, None].expand(-1, x.shape[1] - n_cond),
            ],
            dim=1,
        )
        e, e6 = self.time(sig)  # (B, L, d), (B, L, 6, d)
        ph, pw = cfg.patch[1:]
        grid = (fc + ff, cfg.latent_grid[0] // ph, cfg.latent_grid[1] // pw)
        angles = rope_angles(grid, cfg.head_dim).to(x.device)
        return VideoTokens(x, e, e6, angles, self.text_embedding(text), n_cond, ff)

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
        # the target estimator and the state token's input from it (a deviation from the paper,
        # docs/levers.md); a policy that gains the estimator starts out acting as before
        self.target_estimator = self.target_in = None
        if cfg.estimator is not None:
            self.target_estimator = TargetEstimator(cfg)
            self.target_in = nn.Linear(len(ESTIMATE_FIELDS), d)
            nn.init.zeros_(self.target_in.weight)
            nn.init.zeros_(self.target_in.bias)

    def context(
        self,
        x: WAMInputs,
        token_target: torch.Tensor | None = None,
    ) -> ActionContext:
        """The tokens that do not change while the actions are denoised (state, kinematic,
        registers) with their timestep-0 embeddings; computed once per query.

        ``token_target`` (B, 6), standardised: what the state token reads instead of the
        estimate (training with the true target, ``train_policy(teacher_noise=...)``); the
        estimate is still computed (``ActionContext.estimate``) for the estimator's loss."""
        cfg, b = self.cfg, x.state.shape[0]
        t = self.type_embedding
        head = self.state_in(x.state)[:, None] + t[self.STATE]  # (B, 1, d)
        estimate = None
        if self.target_estimator is not None:
            kin = None
            if cfg.estimator_kinematics:
                kin = kinematic_input(x.features, x.interval_valid, x.acceleration_valid)
            estimate = self.target_estimator(x.image, kin)
            read = estimate if token_target is None else token_target.to(estimate)
            head = head + self.target_in(read)[:, None]
        elif token_target is not None:
            raise ValueError("token_target given, but the model has no target estimator")
        tail = []
        if self.kinematic is not None:
            tail.append(
                self.kinematic(x.features, x.interval_valid, x.acceleration_valid)
                + t[self.KINEMATIC]
            )
        if cfg.registers:
            tail.append(self.registers[None].expand(b, -1, -1) + t[self.REGISTER])
        tail = torch.cat(tail, dim=1) if tail else head[:, :0]  # (B, K + R, d)
        zero = torch.zeros(b, 1, device=head.device, dtype=head.dtype)
        e0, e06 = self.time(zero)  # (B, 1, d), (B, 1, 6, d)
        return ActionContext(head, tail, e0, e06, estimate)

    def embed(
        self,
        x: WAMInputs,
        actions: torch.Tensor,
        sigma_a: torch.Tensor,
        ctx: ActionContext | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Token sequence (B, La, d) and its time embeddings e (B, La, d), e6 (B, La, 6, d),
        La = 1 + H + K + R."""
        cfg = self.cfg
        ctx = ctx or self.context(x)
        acts = self.action_in(actions) + self.action_position + self.type_embedding[self.ACTION]
        tokens = torch.cat([ctx.head, acts, ctx.tail], dim=1)  # (B, La, d)
        ea, ea6 = self.time(sigma_a[:, None].to(acts.dtype))  # (B, 1, d): one sigma per chunk
        n_tail = ctx.tail.shape[1]
        e = torch.cat([ctx.e0, ea.expand(-1, cfg.chunk, -1), ctx.e0.expand(-1, n_tail, -1)], dim=1)
        e6 = torch.cat(
            [ctx.e06, ea6.expand(-1, cfg.chunk, -1, -1), ctx.e06.expand(-1, n_tail, -1, -1)],
            dim=1,
        )
        return tokens, e, e6

    def decode(self, h: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Only the state and action positions of the last hidden states are read."""
        n = 1 + self.cfg.chunk
        h, e = h[:, :n], e[:, :n]  # (B, 1 + H, d): the state and action positions
        shift, scale = (self.head_modulation[:, None] + e[:, :, None]).unbind(dim=2)
        z = self.head_norm(h) * (1 + scale) + shift
        return self.head(z[:, 1:] + self.state_readout(z[:, :1]))  # (B, H, A)


class DynamicWAM(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.video = VideoExpert(cfg)
        self.action = ActionExpert(cfg)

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
        action_context: ActionContext | None = None,
    ) -> WAMOutput:
        """Velocities for the noisy future latents (B, C, Ff, h, w) and actions (B, H, A).

        With ``cached_kv`` the video stream is not run: the action stream attends to the cached
        per-layer video keys and values and ``u_video`` is None.
        """
        ctx = action_context or self.action.context(x)
        xa, ea, ea6 = self.action.embed(x, actions, sigma_a, ctx)  # (B, La, d)
        run_video = cached_kv is None
        if run_video:
            v = self.video.embed(x.cond_latents, future, sigma_v, x.text)
            xv = v.x  # (B, Lv = Lc + Lf, d)
        kv, qk = [], []
        for i, (vb, ab) in enumerate(zip(self.video.blocks, self.action.blocks, strict=True)):
            pa = ab.pre_attention(xa, ea6)  # q, k, v (B, nh, La, hd)
            if run_video:
                pv = vb.pre_attention(xv, v.e6, v.angles)  # q, k, v (B, nh, Lv, hd)
                ov, oa = joint_attention(pv, pa)  # (B, nh, Lv, hd), (B, nh, La, hd)
                if return_kv:
                    kv.append((pv.k, pv.v))
                if return_qk:
                    qk.append((pa.q, pv.k))
                xv = vb.post_attention(xv, ov, pv, v.text, x.text_mask)  # (B, Lv, dv)
            else:
                _, oa = joint_attention(None, pa, cached_kv[i])  # (B, nh, La, hd)
                if return_qk:
                    qk.append((pa.q, cached_kv[i][0]))
            xa = ab.post_attention(xa, oa, pa)  # (B, La, da)
        u_a = self.action.decode(xa, ea)  # (B, H, A)
        u_v = None
        if run_video:
            u_v = self.video.decode(xv[:, v.n_cond :], v.e[:, v.n_cond :], v.future_frames)
        return WAMOutput(
            u_v, u_a, kv if return_kv else None, qk if return_qk else None, ctx.estimate
        )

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
        target: torch.Tensor | None = None,
        lambda_estimate: float = 0.0,
        token_target: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Joint flow-matching loss L_a + lambda_v L_v with independent noise levels.

        ``noise`` = (s_v (B,), s_a (B,), eps_v, eps_a), e.g. a slice of ``draw_noise`` for the
        global batch; by default it is drawn from ``generator``. With ``target`` (B, 6), the
        true target state (``ESTIMATE_FIELDS``), standardised, the estimator's mean squared
        error is added with weight ``lambda_estimate`` (a model with an estimator only). With
        ``token_target`` (B, 6) the state token reads it instead of the estimate (see
        ``ActionExpert.context``), so the action loss no longer trains the estimator.
        """
        if target is not None and self.action.target_estimator is None:
            raise ValueError("target given, but the model has no target estimator")
        if noise is None:
            noise = draw_noise(self.cfg, actions.shape[0], generator)
        dev = actions.device
        s_v, s_a, eps_v, eps_a = (n.to(dev) for n in noise)
        ctx = None if token_target is None else self.action.context(x, token_target)
        out = self(
            x,
            add_noise(future_latents, eps_v, s_v),
            s_v,
            add_noise(actions, eps_a, s_a),
            s_a,
            action_context=ctx,
        )
        err_a = (out.u_action - velocity_target(actions, eps_a)).pow(2).mean(-1)  # (B, H)
        l_a = masked_chunk_mean(err_a, action_mask)
        l_v = (out.u_video - velocity_target(future_latents, eps_v)).pow(2).mean()
        parts = {"loss": l_a + lambda_v * l_v, "action": l_a, "video": l_v}
        if target is not None:
            parts["estimate"] = (out.estimate - target.to(out.estimate)).pow(2).mean()
            parts["loss"] = parts["loss"] + lambda_estimate * parts["estimate"]
        return parts

    # sampling lives in dwamlib.model.sampling; these are its entry points
    def action_field(self, x: WAMInputs, num_steps: int | None = None, cache: bool = True, **kw):
        """The action velocity field of one query (``dwamlib.model.sampling.ActionField``)."""

        return action_field(self, x, num_steps, cache, **kw)

    def predict(self, x: WAMInputs, num_steps: int | None = None, cache: bool = True, **kw):
        """An action chunk (B, H, A) (``dwamlib.model.sampling.predict``)."""

        return predict(self, x, num_steps, cache, **kw)


def video_forward(
    expert: VideoExpert,
    cond: torch.Tensor,
    future: torch.Tensor,
    sigma_v: torch.Tensor,
    text: torch.Tensor,
    text_mask: torch.Tensor | None,
    return_hidden: bool = False,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The video expert on its own (self-attention over video tokens only): the teacher of
    Stage 0b and the student of Stage 1. Returns (u_video (B, C, Ff, h, w), the hidden states
    (B, Lv, d) after each block if ``return_hidden``)."""
    v = expert.embed(cond, future, sigma_v, text)
    xv, hidden = v.x, []
    for blk in expert.blocks:
        pv = blk.pre_attention(xv, v.e6, v.angles)
        att = torch.nn.functional.scaled_dot_product_attention(pv.q, pv.k, pv.v)
        xv = blk.post_attention(xv, att, pv, v.text, text_mask)  # (B, Lv, d)
        if return_hidden:
            hidden.append(xv)
    u = expert.decode(xv[:, v.n_cond :], v.e[:, v.n_cond :], v.future_frames)
    return u, hidden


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
