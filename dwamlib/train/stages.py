"""The training recipe: Stage 0 (VAE, teacher), Stage 1 (distillation), Stages 2 and 3.

Paper appendix "Multi-Stage Training Procedure" (the paper's appendix "Multi-Stage Training
Procedure"):

- Stage 0a trains the causal video VAE on simulator frames and flow renderings; it is frozen for
  everything after. Stage 0b trains the teacher video model (``teacher_tiny``) to predict future
  latents.
- Stage 1 distils the compact video expert from the teacher (``dwamlib.train.distill``).
- Stage 2 trains the action expert and the kinematic module with the video expert frozen
  (lambda_v = 0). Stage 3 refines both jointly, lambda_v annealed 0.01 -> 0.001, the video
  learning rate below the action's (paper: 1e-5 vs 5e-5).
- Initialisation: the distilled video expert, plus the action expert of the ``flow_only``
  ("w/o motion") run for the variants with kinematic tokens; the kinematic module starts fresh;
  the action normalisation is fitted once on the training split and shared (frozen) by all.

Every stage is a ``Trainer`` run in its own folder (resumable, checkpointed) whose final weights
are written to ``<run>/final``.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from dwamlib.dataset import BatchConfig, DemoDataset, WindowSampler, make_batch
from dwamlib.model.checkpoint import load_checkpoint, load_state_strict, save_checkpoint
from dwamlib.model.config import ModelConfig, VAEConfig, get_preset
from dwamlib.model.dynamicwam import (
    DynamicWAM,
    VideoExpert,
    draw_noise,
    video_forward,
)
from dwamlib.model.flow_matching import add_noise, shift_sigma, sigma_schedule, velocity_target
from dwamlib.model.inputs import condition_video, future_video
from dwamlib.model.vae import CausalVideoVAE, vae_loss
from dwamlib.train.data import ItemStream, LatentBatcher, check_views, local_slice
from dwamlib.train.distill import (
    HIDDEN_PAIRS,
    MOTION_PAIRS,
    PCAProjection,
    alignment_map,
    scale_layer_map,
    temporal_differences,
)
from dwamlib.train.schedules import (
    distill_weight,
    gt_weight,
    hidden_weight,
    lambda_v,
    motion_weight,
    sample_mixture,
)
from dwamlib.train.state import state_digest
from dwamlib.train.trainer import TrainConfig, Trainer


def step_generator(seed: int, step: int, micro: int = 0, salt: int = 0) -> torch.Generator:
    """The generator of one optimisation step: the same for every process and every resume."""
    return torch.Generator().manual_seed(((seed * 1_000_003 + step) * 131 + micro) * 17 + salt)


def _save_final(run: Path, tensors: dict, meta: dict) -> Path:
    return save_checkpoint(run / "final", tensors, meta)


def _prefixed(module: torch.nn.Module, prefix: str) -> dict:
    return {f"{prefix}{k}": v for k, v in module.state_dict().items()}


# ---------------------------------------------------------------------------------------------
# Stage 0a: the video VAE
# ---------------------------------------------------------------------------------------------


def train_vae(
    dataset: DemoDataset,
    run: str | Path,
    cfg: TrainConfig,
    model_cfg: ModelConfig | None = None,
    resume: bool = True,
) -> CausalVideoVAE:
    """Stage 0a: the VAE of ``model_cfg`` (default: the default preset's) on the dataset's
    condition and future clips."""
    run = Path(run)
    torch.manual_seed(cfg.seed)
    model_cfg = model_cfg or get_preset().config()
    vae_cfg = model_cfg.vae
    vae = CausalVideoVAE(vae_cfg)
    stream = ItemStream(WindowSampler(dataset.lengths(), 10, seed=cfg.seed))
    check_views(dataset, model_cfg)
    bcfg = BatchConfig(chunk=1, future_frames=4, future_stride=4, cameras=model_cfg.views)

    def clips(items):
        b = make_batch(dataset, items, bcfg)
        cur = b["images"]
        return torch.cat(
            [
                condition_video(cur, b["flow_rgb"], model_cfg),
                future_video(cur, b["future"], model_cfg),
            ]
        )

    def loss_fn(step, micro, rank, world):
        items = stream.global_items(step * cfg.grad_accum + micro, cfg.batch_size)
        video = clips(items[local_slice(cfg.batch_size, rank, world)])
        return vae_loss(vae, video, generator=step_generator(cfg.seed, step, micro, rank))

    meta = dict(stage="vae", vae=asdict(vae_cfg), fingerprint=dataset.fingerprint())
    trainer = Trainer(run, cfg, {"vae": vae}, [{"params": list(vae.parameters())}], loss_fn, meta)
    trainer.fit(resume=resume)
    sample = clips(stream.global_items(0, min(64, stream.per_epoch)))
    vae.fit_latent_statistics(sample)
    _save_final(run, _prefixed(vae, "vae."), {**meta, "history": trainer.history})
    return vae.freeze()


def _final_checkpoint(run: str | Path) -> Path:
    """A run folder's ``final`` checkpoint, or ``run`` itself where it is a checkpoint (the
    shipped ``data/vae``, ``data/teacher``)."""
    run = Path(run)
    return run if (run / "meta.json").exists() else run / "final"


def load_vae(run: str | Path) -> CausalVideoVAE:
    tensors, meta = load_checkpoint(_final_checkpoint(run))
    v = dict(meta["vae"])
    v["image_size"] = tuple(v["image_size"])
    vae = CausalVideoVAE(VAEConfig(**v))
    load_state_strict(vae, tensors, "vae.", str(run))
    return vae.freeze()


# ---------------------------------------------------------------------------------------------
# Stage 0b: the teacher video model, and the video-only flow-matching term shared with Stage 1
# ---------------------------------------------------------------------------------------------


def _run_video(expert, x, noisy, s_v, return_hidden=False):
    """The video expert alone on noisy future latents, conditioned on ``x``."""
    return video_forward(
        expert, x.cond_latents, noisy, s_v, x.text, x.text_mask, return_hidden=return_hidden
    )


def _video_fm(expert, x, fut, s_v, eps_v, return_hidden=False, sigma_weight=None):
    u, hidden = _run_video(expert, x, add_noise(fut, eps_v, s_v), s_v, return_hidden)
    err = (u - velocity_target(fut, eps_v)).pow(2).mean(dim=(1, 2, 3, 4))  # (B,)
    w = torch.ones_like(err) if sigma_weight is None else sigma_weight
    return (w * err).mean(), hidden


def train_teacher(
    batcher: LatentBatcher,
    run: str | Path,
    cfg: TrainConfig,
    teacher_cfg: ModelConfig | None = None,
    resume: bool = True,
) -> VideoExpert:
    run = Path(run)
    teacher_cfg = teacher_cfg or get_preset().teacher_config()
    torch.manual_seed(cfg.seed)
    teacher = VideoExpert(teacher_cfg)

    def loss_fn(step, micro, rank, world):
        sl = local_slice(cfg.batch_size, rank, world)
        x, fut, _, _ = batcher.step_inputs(
            step * cfg.grad_accum + micro, cfg.batch_size, rank, world, variant="flow_only"
        )
        s_v, _, eps_v, _ = draw_noise(
            teacher_cfg, cfg.batch_size, step_generator(cfg.seed, step, micro)
        )
        loss, _ = _video_fm(teacher, x, fut, s_v[sl], eps_v[sl])
        return {"loss": loss, "video": loss.detach()}

    meta = dict(
        stage="teacher",
        model=teacher_cfg.to_dict(),
        fingerprint=batcher.ds.fingerprint(),
        windows=batcher.windows,
        vae=state_digest(batcher.vae),
    )
    trainer = Trainer(
        run, cfg, {"teacher": teacher}, [{"params": list(teacher.parameters())}], loss_fn, meta
    )
    trainer.fit(resume=resume)
    _save_final(run, _prefixed(teacher, "teacher."), {**meta, "history": trainer.history})
    return teacher


def load_video_expert(run: str | Path, prefix: str) -> VideoExpert:
    tensors, meta = load_checkpoint(_final_checkpoint(run))
    cfg = ModelConfig.from_dict(meta["model"])
    expert = VideoExpert(cfg)
    load_state_strict(expert, tensors, prefix, str(run))
    return expert


# ---------------------------------------------------------------------------------------------
# Stage 1: distillation
# ---------------------------------------------------------------------------------------------


class Student(torch.nn.Module):
    """The compact video expert with its distillation adapters and the fixed PCA projections."""

    def __init__(self, cfg: ModelConfig, teacher_cfg: ModelConfig, components: int):
        super().__init__()
        s, t = cfg.video_layers, teacher_cfg.video_layers
        self.hidden_map = scale_layer_map(HIDDEN_PAIRS, s, t)
        self.motion_map = scale_layer_map(MOTION_PAIRS, s, t)
        self.alignment = alignment_map(s, t)
        self.expert = VideoExpert(cfg)
        teacher_layers = sorted(set(self.hidden_map.values()) | set(self.motion_map.values()))
        self.pca = torch.nn.ModuleDict(
            {str(t): PCAProjection(teacher_cfg.video_dim, components) for t in teacher_layers}
        )
        self.hidden_adapters = torch.nn.ModuleDict(
            {str(s): torch.nn.Linear(cfg.video_dim, components) for s in self.hidden_map}
        )
        self.motion_adapters = torch.nn.ModuleDict(
            {str(s): torch.nn.Linear(cfg.video_dim, components) for s in self.motion_map}
        )

    def trainable(self) -> list[torch.nn.Parameter]:
        return (
            list(self.expert.parameters())
            + list(self.hidden_adapters.parameters())
            + list(self.motion_adapters.parameters())
        )


@torch.no_grad()
def fit_pca(
    student: Student, teacher: VideoExpert, batcher: LatentBatcher, windows: int, seed: int = 0
) -> dict[str, float]:
    """PCA of teacher activations: ``windows`` windows (paper: 1,000 episodes x 4 sub-clips),
    2 noise states each. Returns the variance explained per teacher layer."""
    teacher.eval()
    items = batcher.stream.global_items(0, min(windows, batcher.stream.per_epoch))
    feats: dict[str, list] = {k: [] for k in student.pca}
    g = torch.Generator().manual_seed(seed + 99)
    for i in range(0, len(items), 32):
        x, fut, _, _ = batcher.inputs(items[i : i + 32], variant="flow_only")
        for _ in range(2):  # two noise states per sub-clip
            b = fut.shape[0]
            s_v = shift_sigma(torch.rand(b, generator=g))
            eps = torch.randn(fut.shape, generator=g)
            _, hidden = _run_video(teacher, x, add_noise(fut, eps, s_v), s_v, True)
            for k in feats:
                feats[k].append(hidden[int(k) - 1].reshape(-1, hidden[0].shape[-1]))
    for k, proj in student.pca.items():
        proj.fit(torch.cat(feats[k]))
    return {k: float(p.explained.sum()) for k, p in student.pca.items()}


def distill(
    batcher: LatentBatcher,
    teacher: VideoExpert,
    run: str | Path,
    cfg: TrainConfig,
    student_cfg: ModelConfig | None = None,
    components: int = 32,
    pca_windows: int = 512,
    resume: bool = True,
) -> Student:
    run = Path(run)
    student_cfg = student_cfg or batcher.cfg
    torch.manual_seed(cfg.seed)
    student = Student(student_cfg, teacher.cfg, components)
    explained = fit_pca(student, teacher, batcher, pca_windows, cfg.seed)
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    frames = student_cfg.condition_latent_frames + student_cfg.future_latent_frames

    def loss_fn(step, micro, rank, world):
        sl = local_slice(cfg.batch_size, rank, world)
        g = step_generator(cfg.seed, step, micro)
        x, fut, _, _ = batcher.step_inputs(
            step * cfg.grad_accum + micro, cfg.batch_size, rank, world, variant="flow_only"
        )
        s_v = sample_mixture(cfg.batch_size, g)[sl]
        eps = torch.randn((cfg.batch_size, *fut.shape[1:]), generator=g)[sl]
        gt, hidden = _video_fm(
            student.expert, x, fut, s_v, eps, return_hidden=True, sigma_weight=gt_weight(s_v)
        )
        with torch.no_grad():
            _, t_hidden = _run_video(teacher, x, add_noise(fut, eps, s_v), s_v, True)
        hw, mw = hidden_weight(s_v), motion_weight(s_v)
        l_h = sum(
            (
                hw
                * (
                    student.hidden_adapters[str(si)](hidden[si - 1])
                    - student.pca[str(ti)](t_hidden[ti - 1])
                )
                .pow(2)
                .mean(dim=(1, 2))
            ).mean()
            for si, ti in student.hidden_map.items()
        ) / len(student.hidden_map)
        l_m = sum(
            (
                mw
                * (
                    temporal_differences(student.motion_adapters[str(si)](hidden[si - 1]), frames)
                    - temporal_differences(student.pca[str(ti)](t_hidden[ti - 1]), frames)
                )
                .pow(2)
                .mean(dim=(1, 2, 3))
            ).mean()
            for si, ti in student.motion_map.items()
        ) / len(student.motion_map)
        w = distill_weight(step / cfg.steps)
        return {
            "loss": gt + w * (l_h + l_m),
            "gt": gt.detach(),
            "hidden": l_h.detach(),
            "motion": l_m.detach(),
        }

    meta = dict(
        stage="distill",
        model=student_cfg.to_dict(),
        teacher=teacher.cfg.to_dict(),
        fingerprint=batcher.ds.fingerprint(),
        windows=batcher.windows,
        vae=state_digest(batcher.vae),
        pca_explained=explained,
        hidden_map=student.hidden_map,
        motion_map=student.motion_map,
        alignment_map=student.alignment,
        components=components,
    )
    trainer = Trainer(
        run, cfg, {"student": student}, [{"params": student.trainable()}], loss_fn, meta
    )
    trainer.fit(resume=resume)
    # the PCA statistics of the teacher's activations travel with the distilled expert
    tensors = {**_prefixed(student.expert, "video."), **_prefixed(student.pca, "pca.")}
    _save_final(run, tensors, {**meta, "history": trainer.history})
    return student


@torch.no_grad()
def reconstruction_metrics(
    expert: VideoExpert, batcher: LatentBatcher, items: list, steps: int = 10, seed: int = 0
) -> dict[str, float]:
    """Stage-1 reconstruction on held-out windows: sample future latents with ``steps`` Euler
    steps, then latent RMSE, and pixel RMSE and PSNR of the decoded future frames."""
    expert.eval()
    x, fut, _, _ = batcher.inputs(items, variant="flow_only")
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(fut.shape, generator=g)
    sig = sigma_schedule(steps, expert.cfg.shift, expert.cfg.train_timesteps)
    for i in range(steps):
        u, _ = _run_video(expert, x, z, sig[i].expand(z.shape[0]))
        z = z + (sig[i + 1] - sig[i]) * u
    latent_rmse = float((z - fut).pow(2).mean().sqrt())
    b = make_batch(batcher.ds, items, batcher.batch_cfg)
    video = future_video(b["images"], b["future"], batcher.cfg)
    first = batcher.vae.encode(video)[:, :, :1]
    pred = batcher.vae.decode(torch.cat([first, z], dim=2))[:, 1:].clamp(0, 1)
    mse = float((pred - video[:, 1:]).pow(2).mean())
    return {
        "latent_rmse": latent_rmse,
        "pixel_rmse": mse**0.5,
        "psnr_db": float(10 * torch.log10(torch.tensor(1.0 / max(mse, 1e-12)))),
        "windows": len(items),
        "steps": steps,
    }


# ---------------------------------------------------------------------------------------------
# Stages 2 and 3: the world-action model
# ---------------------------------------------------------------------------------------------


def build_policy_model(
    cfg: ModelConfig, video_state: dict, action_state: dict | None, seed: int = 0
) -> DynamicWAM:
    """The distilled video expert, the flow_only run's action expert (kinematic module fresh).
    The fresh parts are initialised from ``seed``: two fresh runs start from the same weights."""
    torch.manual_seed(seed)
    model = DynamicWAM(cfg)
    model.video.load_state_dict(video_state, strict=True)
    if action_state is not None:
        own = model.action.state_dict()
        keep = {k: v for k, v in action_state.items() if not k.startswith("kinematic.")}
        missing = [k for k in own if k not in keep and not k.startswith("kinematic.")]
        if missing:
            raise ValueError(f"the initial action expert lacks {missing[:5]}")
        own.update(keep)
        model.action.load_state_dict(own, strict=True)
    return model


def convert_history(model: DynamicWAM, history_count: int) -> DynamicWAM:
    """``model``'s weights on K = ``history_count`` history intervals at the same stride (the
    motion sweep's K2 / K8 on a trained policy, issue 15: another K without training from
    scratch). Only two tensors depend on K; both index the intervals oldest first, so the K'
    newest intervals keep their weights: the kinematic tokens' interval-position embeddings
    (the intervals a longer history adds, further back, start from the oldest one's) and, with
    an estimator, its first convolution over the history frames (a longer history's extra
    frames start at zero weight, so the estimator reads exactly what it read before; a shorter
    one drops the oldest frames' channels, as if they were grey) and the columns of its head
    that read the descriptors. The 3D RoPE takes the other number of condition latent frames
    (K 8 -> 3)."""
    src = model.cfg
    if not src.uses_flow:
        raise ValueError(f"convert_history: the {src.variant} model has no history to resize")
    if history_count < 1:
        raise ValueError(f"convert_history: history_count must be >= 1, got {history_count}")
    cfg = src.with_history(history_count)
    k0, k1 = src.history_count, history_count
    new = DynamicWAM(cfg)
    state = model.state_dict()
    pos = "action.kinematic.position"
    if pos in state:
        p = state[pos]  # (K, d), oldest first
        state[pos] = torch.cat([p[:1].expand(max(0, k1 - k0), -1), p[max(0, k0 - k1) :]])
    if _PAST_CONV in state and src.estimator_history_frames:  # past frames or renderings
        state[_PAST_CONV] = _resize_past_channels(state[_PAST_CONV], k0, k1)
    if src.estimator_kinematics:  # the descriptors the pixel head reads, interval by interval
        w = state[_KIN_IN]
        state[_KIN_IN] = _resize_kinematic_columns(w, src.estimator_kinematics // k0, k0, k1)
    new.load_state_dict(state, strict=True)
    return new


# The estimator's first convolution: the one tensor whose input channels count history frames.
_PAST_CONV = "action.target_estimator.pixel_net.0.weight"
# The estimator head's first layer: its last inputs are the K intervals' descriptors (a
# kinematic variant's), ``kinematic_input``'s (K, 12 + 2) flattened oldest first.
_KIN_IN = "action.target_estimator.pixel_mlp.0.weight"


def _resize_kinematic_columns(w: torch.Tensor, per: int, k0: int, k1: int) -> torch.Tensor:
    """The pixel head's first layer ``w`` (out, rest + k0 per) on k1 intervals: the k1 newest
    keep their columns, older ones added start at zero (read as nothing, as before)."""
    rest, kin = w[:, : w.shape[1] - per * k0], w[:, w.shape[1] - per * k0 :]
    if k1 > k0:
        kin = torch.cat([kin.new_zeros(w.shape[0], per * (k1 - k0)), kin], 1)
    else:
        kin = kin[:, per * (k0 - k1) :]
    return torch.cat([rest, kin], dim=1)


def _resize_past_channels(w: torch.Tensor, k0: int, k1: int) -> torch.Tensor:
    """The pixel estimator's first convolution ``w`` over k0 past head frames, on k1: its input
    channels are the current frame (3), the K past frames (3 K, oldest first) and the two
    coordinates; the k1 newest frames keep their weights, older ones added start at zero."""
    past = w[:, 3 : 3 + 3 * k0]
    if k1 > k0:
        past = torch.cat([past.new_zeros(w.shape[0], 3 * (k1 - k0), *w.shape[2:]), past], 1)
    else:
        past = past[:, 3 * (k0 - k1) :]
    return torch.cat([w[:, :3], past, w[:, -2:]], dim=1)


def train_policy(
    batcher: LatentBatcher,
    run: str | Path,
    cfg: TrainConfig,
    *,
    variant: str,
    stage: int,
    model: DynamicWAM,
    lambda_anneal_steps: int = 100,
    video_lr_ratio: float = 0.2,
    lambda_estimate: float = 0.1,
    teacher_noise: float | None = None,
    resume: bool = True,
) -> DynamicWAM:
    """Stage 2 (video frozen, lambda_v = 0) or Stage 3 (joint) for one variant. A model with a
    target estimator (``ModelConfig.estimator``) also regresses the target's state relative to
    the grip point, weighted ``lambda_estimate``. With ``teacher_noise`` (a std in
    standardised units) its state token reads the true target state plus N(0, teacher_noise^2)
    instead of the estimate while it trains (teacher forcing; the estimator learns from its own
    loss alone), so the action expert learns to act on where the target is; inference still
    reads the estimate."""
    if teacher_noise is not None:
        if model.action.target_estimator is None:
            raise ValueError("teacher_noise needs a model with a target estimator")
        if not (teacher_noise >= 0):
            raise ValueError(f"teacher_noise must be a std >= 0, got {teacher_noise!r}")
    if stage not in (2, 3):
        raise ValueError(f"stage must be 2 or 3, got {stage}")
    run = Path(run)
    mcfg = model.cfg
    if mcfg.views != batcher.cfg.views:
        raise ValueError(
            f"the model reads the views {mcfg.views}, the batches {batcher.cfg.views}: build it "
            "with cfg.with_views(...) (the weights do not depend on the layout)"
        )
    video_params = list(model.video.parameters())
    for p in video_params:
        p.requires_grad_(stage == 3)
    groups = [{"params": list(model.action.parameters()), "lr": cfg.lr}]
    if stage == 3:
        groups.append({"params": video_params, "lr": cfg.lr * video_lr_ratio})

    def loss_fn(step, micro, rank, world):
        sl = local_slice(cfg.batch_size, rank, world)
        items = batcher.step_items(step * cfg.grad_accum + micro, cfg.batch_size, rank, world)
        x, fut, actions, mask = batcher.inputs(items, variant)
        target = batcher.target_states(items) if mcfg.estimator is not None else None
        noise = tuple(
            n[sl] for n in draw_noise(mcfg, cfg.batch_size, step_generator(cfg.seed, step, micro))
        )
        lv = 0.0 if stage == 2 else lambda_v(step, lambda_anneal_steps)
        token = None
        if teacher_noise is not None:  # the true target, noised, from its own stream
            g = step_generator(cfg.seed, step, micro, salt=1)
            token = target + teacher_noise * torch.randn(target.shape, generator=g)
        out = model.loss(
            x,
            fut,
            actions,
            mask,
            lambda_v=lv,
            noise=noise,
            target=target,
            lambda_estimate=lambda_estimate,
            token_target=token,
        )
        out["lambda_v"] = torch.tensor(lv)
        return out

    meta = dict(
        stage=f"stage{stage}",
        variant=variant,
        model=mcfg.to_dict(),
        fingerprint=batcher.ds.fingerprint(),
        windows=batcher.windows,
        vae=state_digest(batcher.vae),
    )
    trainer = Trainer(run, cfg, {"model": model}, groups, loss_fn, meta)
    trainer.fit(resume=resume)
    policy = batcher.policy(model)
    policy.save(
        run / "policy",
        {
            "stage": stage,
            "variant": variant,
            "history": trainer.history,
            "fingerprint": batcher.ds.fingerprint(),
            **({} if teacher_noise is None else {"teacher_noise": teacher_noise}),
        },
    )
    return model


__all__ = [
    "TrainConfig",
    "build_policy_model",
    "distill",
    "load_vae",
    "load_video_expert",
    "reconstruction_metrics",
    "train_policy",
    "train_teacher",
    "train_vae",
]
