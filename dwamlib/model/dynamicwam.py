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

import math
from dataclasses import dataclass

import torch
from torch import nn

from dwamlib.model.blocks import ActionBlock, TimeEmbedding, VideoBlock, joint_attention
from dwamlib.model.config import ModelConfig, pixel_fold
from dwamlib.model.flow_matching import add_noise, sample_sigmas, velocity_target
from dwamlib.model.inputs import WAMInputs
from dwamlib.model.rope import rope_angles
from dwamlib.motion.descriptors import ACCELERATION_DIMS


@dataclass
class WAMOutput:
    u_video: torch.Tensor | None  # (B, C, Ff, h, w); None when the video stream was cached
    u_action: torch.Tensor  # (B, H, A)
    video_kv: list | None = None  # per layer (k, v) of the video stream, each (B, nh, Lv, hd)
    qk: list | None = None  # per layer (q of the action stream, k of the video stream)
    aux: torch.Tensor | None = None  # (B, aux_target_size): the auxiliary target head, if any
    direct: torch.Tensor | None = None  # (B, H, A): the direct path's mean chunk, if any


@dataclass
class ActionContext:
    """The action-stream tokens that do not change while the actions are denoised, computed once
    per query: the state token (B, 1, d), the kinematic and register tokens (B, Lt, d) and the
    timestep-0 embeddings e0 (B, 1, d), e06 (B, 1, 6, d)."""

    head: torch.Tensor
    tail: torch.Tensor
    e0: torch.Tensor
    e06: torch.Tensor
    target: torch.Tensor | None = None  # (B, 6) the TargetEstimator's estimate, if any
    direct: torch.Tensor | None = None  # (B, H, A) the direct path's mean chunk, if any


def masked_chunk_mean(err: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The mean of per-action errors ``err`` (B, H) over each sample's valid actions (``mask``
    (B, H); None: all), then over samples: every sample weighs the same, so equal shares of a
    batch on several processes average exactly."""
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype)
    return ((err * m).sum(-1) / m.sum(-1).clamp_min(1.0)).mean()


def check_gripper_weight(gripper_weight: float) -> None:
    if not (math.isfinite(gripper_weight) and gripper_weight > 0):
        raise ValueError(f"gripper_weight must be a finite weight > 0, got {gripper_weight!r}")


def channel_mean(err: torch.Tensor, gripper_weight: float = 1.0) -> torch.Tensor:
    """Per-action errors (..., A) -> (...): the mean over the channels with the gripper (the
    last channel) weighted ``gripper_weight`` against each joint, ``sum_c w_c e_c / sum_c w_c``."""
    check_gripper_weight(gripper_weight)
    if gripper_weight == 1.0:
        return err.mean(-1)
    w = torch.ones(err.shape[-1], dtype=err.dtype, device=err.device)
    w[-1] = gripper_weight
    return (err * w).sum(-1) / w.sum()


def _latent_trunk(cin: int, width: int) -> list[nn.Module]:
    """The estimator's conv trunk on a latent grid: (B, cin, h, w) -> (B, width x h/2 x w/2)."""
    return [
        nn.GroupNorm(1, cin),
        nn.Conv2d(cin, width, 3, 1, 1),
        nn.GELU(),
        nn.Conv2d(width, width, 3, 1, 1),
        nn.GELU(),
        nn.Conv2d(width, width, 3, 2, 1),
        nn.GELU(),
        nn.Flatten(),
    ]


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
    """Where the target is, relative to the grip point, and how it moves (``AUX_TARGET_FIELDS``,
    standardised), estimated from the condition latents (B, C, Fc, h, w) by a small conv net:
    the ``aux_target_mode="token"`` lever (issue 15, not in the paper). The probe of the frozen
    VAE's latents (``scripts/probe.py``) shows the position is there to about 1 cm. Optional
    branches on the current frame's latent (``aux_target_frame``) and on the pixels of the
    current and past head frames (``aux_target_pixels``, ``aux_target_past``) add to it; with
    ``aux_target_latents`` off the latents' branch goes, and ``aux_target_state`` decides
    whether the branches also read the robot state; ``aux_target_wrist`` adds a branch on the
    wrist camera's frame."""

    def __init__(self, cfg: ModelConfig, width: int = 64):
        super().__init__()
        self.cfg = cfg  # read at inference (``estimate_shifts``, a sampler setting)
        frames = cfg.condition_latent_frames if cfg.uses_flow else 1
        cin = cfg.latent_channels * frames
        h, w = cfg.latent_grid
        self.size = cfg.aux_target_size
        self.net = None  # without ``aux_target_latents``: the other branches alone
        if cfg.aux_target_latents:
            self.net = nn.Sequential(
                *_latent_trunk(cin, width),
                nn.Linear(width * ((h + 1) // 2) * ((w + 1) // 2), 2 * width),
                nn.GELU(),
                nn.Linear(2 * width, cfg.aux_target_size),
            )

        # ``aux_target_frame``: a second branch on the current frame's own latent and the robot
        # state, added to the first; its last layer starts at zero, so a model that gains it
        # estimates exactly as before
        self.state_in = cfg.state_size if cfg.aux_target_state else 0  # the branches' state
        self.frame_net = None
        if cfg.aux_target_frame:
            c = cfg.latent_channels
            self.frame_net = nn.Sequential(*_latent_trunk(c, width))
            flat = width * ((h + 1) // 2) * ((w + 1) // 2)
            self.frame_mlp = _silent_head(flat + self.state_in, 2 * width, cfg.aux_target_size)

        # ``aux_target_pixels``: a third branch on the observation frame's pixels (CoordConv:
        # the pixel coordinates join the colour channels, so position is easy to read out) and
        # the robot state, zero-started as the second
        self.pixel_net = self.wrist_net = None
        if cfg.aux_target_pixels:
            # the current frame (and the K history frames: the past head frames with
            # ``aux_target_past``, the variant's own with ``aux_target_motion``) + 2 coords
            cin = 3 * (1 + cfg.estimator_history_frames) + 2
            self.pixel_net, flat = _pixel_trunk(cin, cfg.estimator_frame_size)
            # with ``aux_target_motion`` on a kinematic variant the head also reads the
            # descriptors (``kinematic_input``): the renderings say where, they say how fast
            self.kinematics_in = cfg.estimator_kinematics
            self.pixel_mlp = _silent_head(
                flat + self.state_in + self.kinematics_in, 4 * width, cfg.aux_target_size
            )
            if cfg.aux_target_wrist:  # a fourth on the wrist camera's frame, zero-started too
                self.wrist_net, flat = _pixel_trunk(3 + 2, cfg.estimator_frame_size)
                self.wrist_mlp = _silent_head(flat + self.state_in, 4 * width, cfg.aux_target_size)

    def _with_state(self, feat: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([feat, state.to(feat)], dim=-1) if self.state_in else feat

    def forward(
        self,
        cond_latents: torch.Tensor,
        frame: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        image: torch.Tensor | None = None,
        kinematics: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The estimate (B, aux_target_size) from the condition latents (B, C, Fc, h, w); with
        ``aux_target_frame`` also the frame's own latent (B, C, 1, h, w) and the state (B, S);
        with ``aux_target_pixels`` also the observation frame (B, 3, H', W'; with K history
        frames (``estimator_history_frames``) (B, 3 (1 + K), H', W'), with ``aux_target_wrist``
        three channels more, the wrist frame's; ``ObservationEncoder.frame_image``) and the
        state; with ``estimator_kinematics`` also the descriptors (B, K (12 + 2),
        ``kinematic_input``)."""
        b, c, f, h, w = cond_latents.shape
        if self.net is not None:
            out = self.net(cond_latents.reshape(b, c * f, h, w))
        else:
            out = cond_latents.new_zeros(b, self.size)
        if self.frame_net is not None:
            if frame is None or state is None:
                raise ValueError("this target estimator reads the frame's own latent and the state")
            feat = self.frame_net(frame[:, :, 0])
            out = out + self.frame_mlp(self._with_state(feat, state))
        if self.pixel_net is not None:
            if image is None or state is None:
                raise ValueError("this target estimator reads the frame's pixels and the state")
            n, _, ih, iw = image.shape
            p = 0 if self.training else self.cfg.estimate_shifts
            copies = shifted_copies(image, p) if p else image  # (S n, C, H', W'), S = 9 or 1
            ys = torch.linspace(-1, 1, ih, device=image.device, dtype=image.dtype)
            xs = torch.linspace(-1, 1, iw, device=image.device, dtype=image.dtype)
            grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"))[None]
            grid = grid.expand(len(copies), -1, -1, -1)
            s, states = len(copies) // n, state.repeat(len(copies) // n, 1)
            kin = None
            if self.kinematics_in:
                if kinematics is None or kinematics.shape[-1] != self.kinematics_in:
                    got = None if kinematics is None else tuple(kinematics.shape)
                    raise ValueError(
                        f"this target estimator reads the kinematic descriptors (B, "
                        f"{self.kinematics_in}) (kinematic_input), got {got}"
                    )
                kin = kinematics.to(states).repeat(s, 1)
            branches = [(self.pixel_net, self.pixel_mlp, copies)]
            if self.wrist_net is not None:  # the wrist frame: the input's last three channels
                branches = [
                    (self.pixel_net, self.pixel_mlp, copies[:, :-3]),
                    (self.wrist_net, self.wrist_mlp, copies[:, -3:]),
                ]
            for i, (net, mlp, x) in enumerate(branches):
                feat = self._with_state(net(torch.cat([x - 0.5, grid], dim=1)), states)
                if kin is not None and i == 0:  # the head's branch reads the descriptors
                    feat = torch.cat([feat, kin], dim=-1)
                out = out + mlp(feat).reshape(s, n, -1).mean(0)
        return out


def _pixel_trunk(cin: int, size: tuple[int, int]) -> tuple[nn.Sequential, int]:
    """A pixel branch's convolutions on a (cin, H, W) input and their flattened output size: the
    shape of ``scripts/probe.py``'s regressor, three stride-2 convolutions and two more at 1/8 of
    the frame (a sub-pixel displacement between frames must survive); a frame of 128 px or more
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


def shifted_copies(images: torch.Tensor, pixels: int) -> torch.Tensor:
    """The 3 x 3 copies of ``images`` (B, C, H, W) shifted by -``pixels``, 0 and ``pixels`` in
    each direction, edge-padded (as the estimator's fit shifts them): (9 B, C, H, W), copy-major
    (``out[k * B + i]`` is image i's k-th copy; the unshifted one is k = 4)."""
    p = pixels
    _, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (p,) * 4, mode="replicate")
    offsets = [(dy, dx) for dy in (-p, 0, p) for dx in (-p, 0, p)]
    return torch.cat([padded[:, :, p + dy : p + dy + h, p + dx : p + dx + w] for dy, dx in offsets])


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
        # training only (a deviation from the paper, issue 15): the target's state relative to
        # the grip point regressed from the state token's last hidden state
        # ("head"), or estimated from the condition latents and fed to the state token ("token")
        token = cfg.target_token
        head = bool(cfg.aux_target_size) and not token
        self.aux_head = nn.Linear(d, cfg.aux_target_size) if head else None
        self.target_estimator = TargetEstimator(cfg) if token else None
        self.target_in = nn.Linear(cfg.aux_target_size, d) if token else None
        if token:  # a policy that gains the token starts out acting as before
            nn.init.zeros_(self.target_in.weight)
            nn.init.zeros_(self.target_in.bias)
        self.direct = None  # ``action_direct``: the state and the token's target to the chunk
        if cfg.action_direct:
            from dwamlib.baselines.nets import ChunkMLP

            inputs = cfg.state_size + cfg.aux_target_size + cfg.text_dim
            self.direct = ChunkMLP(inputs, cfg.chunk, cfg.action_size, width=cfg.action_direct)
            nn.init.zeros_(self.direct.net[-1].weight)  # it starts at zero: acting as before
            nn.init.zeros_(self.direct.net[-1].bias)

    def context(
        self,
        x: WAMInputs,
        token_target: torch.Tensor | None = None,
        own_velocity: torch.Tensor | None = None,
    ) -> ActionContext:
        """The tokens that do not change while the actions are denoised (state, kinematic,
        registers) with their timestep-0 embeddings; computed once per query.

        ``token_target`` (B, 6), standardised: what the target token reads instead of the
        estimate (training with the true target, ``train_policy(teacher_noise=...)``); the
        estimate is still computed (``ActionContext.target``) for the auxiliary loss. Where
        ``own_velocity`` (B,) is true the token reads the estimate's own velocity (detached)
        and ``token_target``'s position (``train_policy(teacher_blind_start=True)``)."""
        cfg, b = self.cfg, x.state.shape[0]
        t = self.type_embedding
        head = self.state_in(x.state)[:, None] + t[self.STATE]  # (B, 1, d)
        target = None
        if own_velocity is not None and token_target is None:
            raise ValueError("own_velocity mixes the estimate into token_target: give it too")
        if self.target_estimator is not None:
            kin = None
            if cfg.estimator_kinematics:
                kin = kinematic_input(x.features, x.interval_valid, x.acceleration_valid)
            target = self.target_estimator(x.cond_latents, x.frame, x.state, x.image, kin)
            read = target if token_target is None else token_target.to(target)
            if own_velocity is not None:  # AUX_TARGET_FIELDS: dx dy dz, then vx vy vz
                vel = torch.arange(read.shape[-1], device=read.device) >= 3
                swap = own_velocity.to(torch.bool)[:, None] & vel
                read = torch.where(swap, target.detach(), read)
            head = head + self.target_in(read)[:, None]
            direct = None if self.direct is None else self.direct_chunk(x, read)
        elif token_target is not None:
            raise ValueError("token_target given, but the model has no target token")
        else:
            direct = None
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
        return ActionContext(head, tail, e0, e06, target, direct)

    def direct_chunk(self, x: WAMInputs, target: torch.Tensor) -> torch.Tensor:
        """The direct path's mean chunk (B, H, A) of normalised actions from the state, the
        target the token reads (B, 6) and the instruction's mean token embedding. The flow then
        models the residual ``r = a - direct``: ``r_s = (1 - s) r + s eps = a_s - (1 - s) direct``
        and its velocity ``eps - r = u + direct``, so ``DynamicWAM.forward`` feeds the action
        tokens ``a_s - (1 - s) direct`` and returns ``u_r - direct``: in the actions' own frame,
        which sampling, RTC and the loss keep using unchanged."""
        return self.direct(self.direct_features(x, target))

    @staticmethod
    def direct_features(x: WAMInputs, target: torch.Tensor) -> torch.Tensor:
        """The direct path's input (B, S + 6 + text_dim): the state, the target, the mean of
        the instruction's valid token embeddings."""
        m = x.text_mask.to(x.text.dtype)[..., None]  # (B, Lt, 1)
        text = (x.text * m).sum(1) / m.sum(1).clamp_min(1.0)  # (B, text_dim)
        return torch.cat([x.state, target.to(x.state), text.to(x.state)], dim=-1)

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
        direct = None if ctx.direct is None else ctx.direct.detach()  # trained by its own loss
        if direct is not None:  # the flow reads the residual around the direct chunk
            actions = actions - (1 - sigma_a.reshape(-1, 1, 1).to(actions)) * direct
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
        if direct is not None:  # the residual's velocity, back in the actions' frame
            u_a = u_a - direct
        u_v = None
        if run_video:
            u_v = self.video.decode(xv[:, v.n_cond :], v.e[:, v.n_cond :], v.future_frames)
        aux = ctx.target  # the estimate the state token read ("token"), or the head's
        if self.action.aux_head is not None:
            aux = self.action.aux_head(self.action.head_norm(xa[:, 0]))  # (B, aux_target_size)
        return WAMOutput(
            u_v, u_a, kv if return_kv else None, qk if return_qk else None, aux, ctx.direct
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
        aux_target: torch.Tensor | None = None,
        lambda_aux: float = 0.0,
        token_target: torch.Tensor | None = None,
        own_velocity: torch.Tensor | None = None,
        lambda_direct: float = 1.0,
        gripper_weight: float = 1.0,
    ) -> dict[str, torch.Tensor]:
        """Joint flow-matching loss L_a + lambda_v L_v with independent noise levels.

        ``noise`` = (s_v (B,), s_a (B,), eps_v, eps_a), e.g. a slice of ``draw_noise`` for the
        global batch; by default it is drawn from ``generator``. With ``aux_target`` (B,
        aux_target_size), standardised, the auxiliary head's mean squared error is added with
        weight ``lambda_aux`` (``ModelConfig.aux_target_size`` > 0 only). With ``token_target``
        (B, 6) the target token reads it instead of the estimate (see ``ActionExpert.context``),
        so the action loss no longer trains the estimator; where ``own_velocity`` (B,) is true
        its velocity is the estimate's, detached. A model with the direct path
        (``ModelConfig.action_direct``) adds its chunk's mean squared error to the actions,
        weighted ``lambda_direct``: the direct path learns from it alone, the flow its residual.
        ``gripper_weight`` weighs the gripper channel (the last action) against each joint in
        the per-action error, ``sum_c w_c e_c / sum_c w_c`` (1: the plain mean over channels;
        a training lever of issue 15, not in the paper).
        """
        if aux_target is not None and not self.cfg.aux_target_size:
            raise ValueError(
                "aux_target given, but the model has no auxiliary head (aux_target_size 0)"
            )
        if noise is None:
            noise = draw_noise(self.cfg, actions.shape[0], generator)
        dev = actions.device
        s_v, s_a, eps_v, eps_a = (n.to(dev) for n in noise)
        ctx = None if token_target is None else self.action.context(x, token_target, own_velocity)
        out = self(
            x,
            add_noise(future_latents, eps_v, s_v),
            s_v,
            add_noise(actions, eps_a, s_a),
            s_a,
            action_context=ctx,
        )
        err_a = channel_mean(
            (out.u_action - velocity_target(actions, eps_a)).pow(2), gripper_weight
        )
        l_a = masked_chunk_mean(err_a, action_mask)
        l_v = (out.u_video - velocity_target(future_latents, eps_v)).pow(2).mean()
        parts = {"loss": l_a + lambda_v * l_v, "action": l_a, "video": l_v}
        if out.direct is not None:
            err_d = (out.direct - actions).pow(2).mean(-1)
            parts["direct"] = masked_chunk_mean(err_d, action_mask)
            parts["loss"] = parts["loss"] + lambda_direct * parts["direct"]
        if aux_target is not None:
            parts["aux"] = (out.aux - aux_target.to(out.aux)).pow(2).mean()
            parts["loss"] = parts["loss"] + lambda_aux * parts["aux"]
        return parts

    # sampling lives in dwamlib.model.sampling; these are its entry points
    def action_field(self, x: WAMInputs, num_steps: int | None = None, cache: bool = True, **kw):
        """The action velocity field of one query (``dwamlib.model.sampling.ActionField``)."""
        from dwamlib.model.sampling import action_field

        return action_field(self, x, num_steps, cache, **kw)

    def predict(self, x: WAMInputs, num_steps: int | None = None, cache: bool = True, **kw):
        """An action chunk (B, H, A) (``dwamlib.model.sampling.predict``)."""
        from dwamlib.model.sampling import predict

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
