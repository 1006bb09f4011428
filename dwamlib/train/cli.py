"""``python -m dwamlib train ...`` (also under ``torchrun --nproc-per-node N -m dwamlib train``);
``train --recipe`` is the recipe's (``dwamlib.recipe.recipe_command``).

``--pipeline`` trains every stage and variant; ``--sweep`` (after the pipeline, same ``--out``)
trains the full variant once per motion setting (K, Delta, rendering scale)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from dwamlib.dataset import DemoDataset
from dwamlib.train import stages
from dwamlib.train.data import LatentBatcher
from dwamlib.train.pipeline import (
    PipelineConfig,
    _load_model,
    run_motion_sweep,
    run_pipeline,
    trainable_preset,
)
from dwamlib.train.trainer import init_distributed
from dwamlib.utils.io import atomic_write_json


def _with(tcfg, args):
    changes = {}
    if args.steps is not None:  # 0 is refused by the parser, never read as "not given"
        changes["steps"] = args.steps
    if args.batch_size is not None:
        changes["batch_size"] = args.batch_size
    return replace(tcfg, **changes) if changes else tcfg


def train_command(args) -> None:
    if args.data is None:
        raise SystemExit("train: give --data (a dataset folder from `collect`) or --recipe")
    init_distributed()
    pcfg = replace(
        PipelineConfig.quick() if args.quick else PipelineConfig(),
        preset=args.preset,
        views=tuple(args.views.split(",")),
    )
    preset = trainable_preset(args.preset)
    if args.pipeline:
        summary = run_pipeline(args.data, args.out, pcfg)
        for v, p in summary["policies"].items():
            print(f"{v:>15}: {p}")
        print("Stage-1 reconstruction:", summary["reconstruction"])
        return
    if args.sweep:
        for name, p in run_motion_sweep(args.data, args.out, pcfg).items():
            print(f"{name:>6}: {p}")
        return
    if args.stage is None:
        raise SystemExit("train: give --stage vae|teacher|1|2|3 or --pipeline")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "command.json", {k: v for k, v in vars(args).items()})
    ds = DemoDataset(args.data, "train")
    if args.stage == "vae":
        stages.train_vae(ds, out, _with(pcfg.vae, args), preset.config(views=pcfg.views))
        return

    def need(flag, what):
        if getattr(args, flag) is None:
            raise SystemExit(f"train --stage {args.stage} needs --{flag} ({what})")
        return getattr(args, flag)

    vae = stages.load_vae(need("vae", "the Stage-0a run folder"))
    k = ds.motion_cfg.history_count
    batcher = LatentBatcher(ds, vae, preset.config(history_count=k, views=pcfg.views))
    if args.stage == "teacher":
        stages.train_teacher(
            batcher, out, _with(pcfg.teacher, args), preset.teacher_config(views=pcfg.views)
        )
    elif args.stage == "1":
        teacher = stages.load_video_expert(need("teacher", "the Stage-0b run folder"), "teacher.")
        stages.distill(
            batcher, teacher, out, _with(pcfg.distill, args), pca_windows=pcfg.pca_windows
        )
    elif args.stage == "2":
        video = stages.load_video_expert(need("init", "the Stage-1 run folder"), "video.")
        model = stages.build_policy_model(
            batcher.cfg.with_variant(args.variant), video.state_dict(), None
        )
        stages.train_policy(
            batcher, out, _with(pcfg.stage2, args), variant=args.variant, stage=2, model=model
        )
    elif args.stage == "3":
        model = _load_model(Path(need("init", "the Stage-2 run folder")) / "policy")
        stages.train_policy(
            batcher,
            out,
            _with(pcfg.stage3, args),
            variant=args.variant,
            stage=3,
            model=model,
            lambda_anneal_steps=pcfg.lambda_anneal_steps,
            video_lr_ratio=pcfg.video_lr_ratio,
        )
