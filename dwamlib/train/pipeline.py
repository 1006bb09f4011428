"""``python -m dwamlib train --pipeline``: every stage and every variant, in order, resumable.

    runs/<name>/vae              Stage 0a
    runs/<name>/teacher          Stage 0b (teacher_tiny)
    runs/<name>/distill          Stage 1 (+ reconstruction.json)
    runs/<name>/<variant>_s2     Stage 2, video expert frozen
    runs/<name>/<variant>_s3     Stage 3, joint; <variant>_s3/policy is the trained policy

Order of the variants: ``flow_only`` first (its action expert initialises ``kinematic_only`` and
``full``, as in the paper), then ``static``, ``kinematic_only``, ``full``, and the
``rgb_history`` control (past RGB frames in place of the flow renderings; trained like
``flow_only``). Every variant gets the same Stage-2 and Stage-3 budget. A stage whose ``final``
(or ``policy``) folder exists is skipped; an interrupted stage resumes from its last checkpoint.

``run_motion_sweep`` trains the ``full`` variant once per motion setting (history length K,
stride Delta, rendering scale: the paper's sensitivity study) on the same episodes, with the
history flow recomputed for each setting (``dwamlib.dataset.derive_motion``):

    runs/<name>/sweep/<setting>/demos      the episodes linked, the motion recomputed
    runs/<name>/sweep/<setting>/full_s2, full_s3
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from dwamlib.dataset import DemoDataset, derive_motion
from dwamlib.model.checkpoint import load_checkpoint, load_state_strict
from dwamlib.model.config import (
    DEFAULT_PRESET,
    VARIANTS,
    ModelConfig,
    get_preset,
    trainable_presets,
)
from dwamlib.model.dynamicwam import DynamicWAM
from dwamlib.motion import DescriptorStats, MotionConfig
from dwamlib.train import stages
from dwamlib.train.data import LatentBatcher
from dwamlib.train.trainer import TrainConfig
from dwamlib.utils.io import atomic_write_json

VARIANT_ORDER = ("flow_only", "static", "kinematic_only", "full", "rgb_history")


def policy_dir(runs: str | Path, variant: str) -> Path:
    """Where a run folder keeps a variant's trained policy: runs/<variant>/policy in a recipe's
    folder (``train --recipe``, it holds ``recipe.json``), runs/<variant>_s3/policy in this
    pipeline's."""
    runs = Path(runs)
    if (runs / "recipe.json").exists():
        return runs / variant / "policy"
    return runs / f"{variant}_s3" / "policy"


def policy_dirs(runs: str | Path, names=VARIANTS) -> dict[str, Path]:
    """{variant: policy_dir(runs, variant)} for the given variants (the paper's four)."""
    return {v: policy_dir(runs, v) for v in names}


@dataclass
class PipelineConfig:
    vae: TrainConfig = field(
        default_factory=lambda: TrainConfig(steps=600, batch_size=16, lr=2e-3, warmup=30)
    )
    teacher: TrainConfig = field(
        default_factory=lambda: TrainConfig(steps=600, batch_size=16, lr=1e-3, warmup=30)
    )
    distill: TrainConfig = field(
        default_factory=lambda: TrainConfig(steps=600, batch_size=16, lr=1e-3, warmup=30)
    )
    stage2: TrainConfig = field(
        default_factory=lambda: TrainConfig(steps=800, batch_size=16, lr=1e-3, warmup=40)
    )
    stage3: TrainConfig = field(
        default_factory=lambda: TrainConfig(steps=400, batch_size=16, lr=5e-4, warmup=20)
    )
    lambda_anneal_steps: int = 100  # paper: 2,000 of 40,000 Stage-3 steps
    video_lr_ratio: float = 0.2  # paper: 1e-5 / 5e-5
    pca_windows: int = 512
    pca_components: int = 32
    reconstruction_windows: int = 32
    variants: tuple[str, ...] = VARIANT_ORDER
    preset: str = DEFAULT_PRESET  # the model size (dwamlib.model.config.PRESETS)
    # the camera layout (ModelConfig.views): the head view, then the views tiled below it
    views: tuple[str, ...] = ("head",)

    @classmethod
    def quick(cls) -> PipelineConfig:
        """A few steps per stage: checks that everything runs (CI, notebooks)."""

        def t(steps, lr):
            return TrainConfig(
                steps=steps, batch_size=8, lr=lr, warmup=2, ckpt_every=steps, log_every=2
            )

        return cls(
            vae=t(20, 2e-3),
            teacher=t(10, 1e-3),
            distill=t(10, 1e-3),
            stage2=t(10, 1e-3),
            stage3=t(6, 5e-4),
            lambda_anneal_steps=3,
            pca_windows=32,
            reconstruction_windows=8,
        )


def trainable_preset(name: str):
    """The preset ``name``, refused by name where it cannot be trained here."""
    preset = get_preset(name)
    if not preset.trainable:
        raise ValueError(
            f"the {name!r} preset cannot be trained here ({preset.about}); trainable presets: "
            f"{trainable_presets()}"
        )
    return preset


def run_pipeline(
    data: str | Path, out: str | Path, cfg: PipelineConfig | None = None, progress: bool = True
) -> dict:
    """Train every stage and variant; returns the policy folders and the Stage-1 metrics."""
    cfg = cfg or PipelineConfig()
    for tcfg in (cfg.vae, cfg.teacher, cfg.distill, cfg.stage2, cfg.stage3):
        tcfg.progress = progress
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "pipeline_config.json", asdict(cfg))
    preset = trainable_preset(cfg.preset)
    train = DemoDataset(data, "train")
    val = DemoDataset(data, "validation")
    # Stage 0a
    if (out / "vae" / "final").exists():
        vae = stages.load_vae(out / "vae")
    else:
        vae = stages.train_vae(train, out / "vae", cfg.vae, preset.config(views=cfg.views))
    k = train.motion_cfg.history_count
    batcher = LatentBatcher(
        train, vae, preset.config(history_count=k, views=cfg.views), seed=cfg.stage2.seed
    )
    # Stage 0b
    if (out / "teacher" / "final").exists():
        teacher = stages.load_video_expert(out / "teacher", "teacher.")
    else:
        teacher = stages.train_teacher(
            batcher, out / "teacher", cfg.teacher, preset.teacher_config(views=cfg.views)
        )
    # Stage 1
    if (out / "distill" / "final").exists():
        student_video = stages.load_video_expert(out / "distill", "video.")
    else:
        student_video = stages.distill(
            batcher,
            teacher,
            out / "distill",
            cfg.distill,
            components=cfg.pca_components,
            pca_windows=cfg.pca_windows,
        ).expert
    recon_path = out / "distill" / "reconstruction.json"
    if not recon_path.exists():
        vb = LatentBatcher(val, vae, batcher.cfg, text=batcher.text) if len(val) else None
        src = vb or batcher
        items = src.stream.global_items(0, min(cfg.reconstruction_windows, src.stream.per_epoch))
        metrics = stages.reconstruction_metrics(student_video, src, items)
        metrics["split"] = "validation" if vb else "train (no validation episodes)"
        atomic_write_json(recon_path, metrics)
    # Stages 2 and 3 for every variant
    policies = {}
    donor_action = None
    for variant in cfg.variants:
        init_action = donor_action if variant in ("kinematic_only", "full") else None
        model = train_variant(batcher, student_video, out, variant, cfg, init_action)
        policies[variant] = str(policy_dir(out, variant))
        if variant == "flow_only":
            donor_action = {k: v.clone() for k, v in model.action.state_dict().items()}
    summary = {"policies": policies, "reconstruction": _read_json(recon_path)}
    atomic_write_json(out / "pipeline_summary.json", summary)
    return summary


def train_variant(
    batcher: LatentBatcher,
    student_video,
    out: Path,
    variant: str,
    cfg: PipelineConfig,
    init_action: dict | None = None,
) -> DynamicWAM:
    """Stage 2 then Stage 3 of one variant into ``out/<variant>_s2`` and ``_s3`` (skipped where
    the policy exists); the model's K follows the batcher's dataset."""
    s2, s3 = out / f"{variant}_s2", out / f"{variant}_s3"
    if (s3 / "policy" / "meta.json").exists():
        return _load_model(s3 / "policy")
    model = stages.build_policy_model(
        batcher.cfg.with_variant(variant), student_video.state_dict(), init_action
    )
    if (s2 / "policy" / "meta.json").exists():
        model = _load_model(s2 / "policy")
    else:
        model = stages.train_policy(batcher, s2, cfg.stage2, variant=variant, stage=2, model=model)
    return stages.train_policy(
        batcher,
        s3,
        cfg.stage3,
        variant=variant,
        stage=3,
        model=model,
        lambda_anneal_steps=cfg.lambda_anneal_steps,
        video_lr_ratio=cfg.video_lr_ratio,
    )


def sweep_settings(base: MotionConfig, fixed_scale: float) -> dict[str, MotionConfig]:
    """The sensitivity study's motion settings around ``base`` (the paper's Sections 4-5 and
    appendix "Evaluation Details"): history
    length K in {2, 4, 8}, stride Delta in {2, 4, 8}, rendering scale p95 / p99 / fixed
    (``fixed_scale`` flow-grid pixels). The base setting appears once, as ``base``."""
    return {
        "base": base,
        "K2": replace(base, history_count=2),
        "K8": replace(base, history_count=8),
        "D2": replace(base, policy_stride=2),
        "D8": replace(base, policy_stride=8),
        "p95": replace(base, percentile=95.0),
        "fixed": replace(base, render_scale=float(fixed_scale)),
    }


def default_fixed_scale(stats: DescriptorStats) -> float:
    """A fixed rendering scale for the sweep: the training set's mean p99 displacement
    (descriptor 4, flow-grid pixels), so that a typical interval renders as bright as with
    its own p99 and only the per-interval normalisation is taken away."""
    return round(float(stats.mean[3]), 3)


def run_motion_sweep(
    data: str | Path,
    out: str | Path,
    cfg: PipelineConfig | None = None,
    settings: dict[str, MotionConfig] | None = None,
    variant: str = "full",
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, str]:
    """Train ``variant`` once per motion setting on the episodes of ``data``, reusing the VAE
    and the distilled video expert of ``out`` (run ``run_pipeline`` first). Every setting,
    the base one included, gets the same recipe: Stage 2 and Stage 3 from the distilled video
    expert with a fresh action expert. Resumable. Returns {setting: policy folder}."""
    cfg = cfg or PipelineConfig()
    for tcfg in (cfg.stage2, cfg.stage3):
        tcfg.progress = progress
    data, out = Path(data), Path(out)
    if not (out / "distill" / "final").exists():
        raise FileNotFoundError(f"{out / 'distill'} has no final video expert: run the pipeline")
    base_ds = DemoDataset(data, "train")
    if settings is None:
        settings = sweep_settings(base_ds.motion_cfg, default_fixed_scale(base_ds.descriptor_stats))
    vae = stages.load_vae(out / "vae")
    student_video = stages.load_video_expert(out / "distill", "video.")
    text = None
    policies, index = {}, {}
    for name, mcfg in settings.items():
        root = out / "sweep" / name
        policy = policy_dir(root, variant)
        demos = data if mcfg == base_ds.motion_cfg else root / "demos"
        index[name] = {
            "motion": mcfg.to_dict(),
            "data": str(demos.resolve()),
            "policy": str(policy.resolve()),
        }
        if not (policy / "meta.json").exists():
            if demos != data:
                derive_motion(data, demos, mcfg, workers=workers, progress=progress)
            ds = DemoDataset(demos, "train")
            k = mcfg.history_count
            batcher = LatentBatcher(
                ds,
                vae,
                trainable_preset(cfg.preset).config(history_count=k, views=cfg.views),
                text=text,
                seed=cfg.stage2.seed,
            )
            text = batcher.text
            if progress:
                print(
                    f"-- motion sweep {name}: K {mcfg.history_count}, "
                    f"Delta {mcfg.policy_stride}, {mcfg.scale_label}"
                )
            train_variant(batcher, student_video, root, variant, cfg)
        policies[name] = str(policy)
    atomic_write_json(out / "sweep" / "settings.json", index)
    return policies


def load_sweep(out: str | Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """The sweep of a run folder: ({setting: policy folder}, {setting: its dataset})."""
    path = Path(out) / "sweep" / "settings.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: train the sweep first (`python -m dwamlib train --sweep "
            f"--data D --out {out}`)"
        )
    index = _read_json(path)
    return (
        {n: Path(e["policy"]) for n, e in index.items()},
        {n: Path(e["data"]) for n, e in index.items()},
    )


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def _load_model(policy_dir: Path) -> DynamicWAM:
    tensors, meta = load_checkpoint(policy_dir)
    model = DynamicWAM(ModelConfig.from_dict(meta["model"]))
    load_state_strict(model, tensors, "model.", str(policy_dir))
    return model
