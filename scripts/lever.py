"""One lever of the competent-policy study: train a DynamicWAM variant on a dataset, then
evaluate any policies on the study's fixed small protocol.

    python scripts/lever.py train --data runs/levers/demos200 --init data/policies/full \\
        --out runs/levers/L1 --stage 3 --steps 3000
    python scripts/lever.py eval --policy L1=runs/levers/L1/policy --policy \\
        shipped=data/policies/full --out runs/levers/eval
    python scripts/lever.py fit --policy L1=runs/levers/L1/policy --data runs/levers/demos200
    python scripts/lever.py eval --policy L18_n05=data/levers/L18 --out runs/levers/eval \\
        --sampler action_noise_scale=0.5          # the same weights, sampled otherwise
    python scripts/lever.py grasp --policy L18=data/levers/L18  # where the gripper first shuts
    python scripts/lever.py derive --data runs/levers/hold200 --setting D8 \\
        --out runs/levers/hold200_D8            # the motion sweep's stride 8 on the same episodes
    python scripts/lever.py estimator --policy runs/levers/L8/policy --out runs/levers/L8e
    python scripts/lever.py token --policy L18=data/levers/L18  # the estimate; the truth instead
    python scripts/lever.py relabel --policy data/levers/L18 --data runs/levers/hold200 \\
        --out runs/levers/hold200_dagger --episodes 20   # the policy drives, the expert labels
    python scripts/lever.py first-look --policy runs/levers/L30q/round0/policy \\
        --holds 0.4,0.8                   # the first query's estimate after a longer look
    python scripts/lever.py transplant --policy runs/levers/L24/policy --estimator \\
        runs/levers/L18f128/round0/policy --out runs/levers/L24_f128   # another's estimator
    python scripts/lever.py execution --policy L18=data/levers/L18 --out runs/levers/exec \\
        --latency 0.4 --executions sync,rtc     # realtime clock: synchronous vs RTC
    python scripts/lever.py latency --policy L18=data/levers/L18 --policy \\
        oracle_state=data/references/oracle_state --out runs/levers/latency --trials 10
    python scripts/lever.py visual --policy L18=data/levers/L18 --out runs/levers/visual \\
        --trials 20                             # background, object colour, lighting shifts

The protocol (README "Competent policies: the lever log"): the 12 tasks x 5 seeds
(10000..10004), held-out instructions, the synchronous protocol (frozen clock, 16 actions per
query), episodes capped at 8 s (every success of the shipped policies came within 3 s); the same
for every row. Trials are kept in ``--out/levers.jsonl`` (a rerun resumes) and every result is
appended to ``--log`` as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

LEVER_TRIALS, LEVER_SECONDS = 5, 8.0
# The ablation under L18's recipe (scripts/recipe_variant.sh): the lever row that stands for
# each variant; ``full`` is L18 itself, ``full_nopast`` the full variant whose estimator reads
# the current frame alone (motion only through the flow frames and the kinematic tokens),
# ``flow_only_nopast`` the same for flow_only (motion only through the flow frames).
RECIPE_ROWS = {
    "static": "static_240",
    "flow_only": "flow_only_240",
    "kinematic_only": "kinematic_only_240",
    "full": "L18_240",
    "full_nopast": "full_nopast_240",
    "flow_only_nopast": "flow_only_nopast_240",
    "kinematic_only_nopast": "kinematic_only_nopast_240",
}
# The RGB control under the same recipe: past head frames in place of flow_only's renderings
# (with PAST=0 too, where the condition frames are the policy's only view of the past).
RGB_ROWS = {
    "flow_only": "flow_only_240",
    "rgb_history": "rgb_history_240",
    "flow_only_nopast": "flow_only_nopast_240",
    "rgb_history_nopast": "rgb_history_nopast_240",
}
# The motion sweep under the same recipe (scripts/recipe_sweep.sh SETTING): L18 is the base
# setting (K 4, Delta 4, p99); K2 / K8 convert L18's weights to another K (convert_history).
SWEEP_ROWS = {
    "base": "L18_240",
    "K2": "sweep_K2_240",
    "K8": "sweep_K8_240",
    "D2": "sweep_D2_240",
    "D8": "sweep_D8_240",
    "p95": "sweep_p95_240",
    "fixed": "sweep_fixed_240",
}


def descriptor_stats(ds, path):
    """The dataset's descriptor statistics, or an exit that names the folder without them."""
    if ds.descriptor_stats is None:
        raise SystemExit(f"{path} has no descriptor_stats.json")
    return ds.descriptor_stats


def train_config(args, warmup: int):
    """The trainer's settings from a command's --steps, --batch, --lr, --seed and --ema
    (checkpoints at every quarter of the run)."""
    from dwamlib.train.trainer import TrainConfig

    return TrainConfig(
        steps=args.steps,
        batch_size=args.batch,
        lr=args.lr,
        warmup=warmup,
        ckpt_every=max(1, args.steps // 4),
        seed=args.seed,
        ema_decay=getattr(args, "ema", 0.0),
    )


def train(args) -> None:
    import torch

    from dwamlib.dataset import DemoDataset
    from dwamlib.model import DynamicWAM
    from dwamlib.model.config import AUX_TARGET_FIELDS
    from dwamlib.policy import Policy
    from dwamlib.train import stages
    from dwamlib.train.data import LatentBatcher
    from dwamlib.train.estimator import ESTIMATOR_PREFIX

    torch.set_num_threads(args.threads)
    init = Policy.load(args.init)
    ds = DemoDataset(args.data, "train")
    args.variant = args.variant or init.cfg.variant
    k = ds.motion_cfg.history_count
    if args.keep_norm and k != init.cfg.history_count:  # derived data of another K (K2, K8)
        print(f"K {init.cfg.history_count} -> {k}: converted from the weights of {args.init}")
        model = stages.convert_history(init.model, k)
        init = init.with_model(model, replace(init.motion_cfg, history_count=k))
    if args.variant != init.cfg.variant or args.no_past:  # the trunk serving another variant
        print(f"{args.variant}: converted from the {init.cfg.variant} weights of {args.init}")
        past = False if args.no_past else None
        init = init.with_model(stages.convert_variant(init.model, args.variant, past=past))
        init.meta["variant"] = args.variant
    cfg = init.cfg.with_variant(args.variant)
    model = init.model
    if args.views is not None:  # another camera layout: the weights carry over (3D RoPE)
        cfg = cfg.with_views(tuple(args.views.split(",")))
    if args.aux_target:  # the auxiliary target head or token, new; everything else carries over
        cfg = replace(cfg, aux_target_size=len(AUX_TARGET_FIELDS), aux_target_mode=args.aux_mode)
    if args.aux_frame:  # the estimator's second branch: the frame's own latent and the state
        cfg = replace(cfg, aux_target_frame=True)
    if cfg != init.cfg.with_variant(args.variant):
        moved = DynamicWAM(cfg)
        missing, unexpected = moved.load_state_dict(model.state_dict(), strict=False)
        new = ("action.aux_head.", ESTIMATOR_PREFIX, "action.target_in.")
        if unexpected or any(not k.startswith(new) for k in missing):
            raise SystemExit(f"{args.init} does not fit {cfg}: {missing} {unexpected}")
        model = moved
    kw = dict(
        seed=args.seed,
        windows_per_episode=args.windows,
        resample_windows=not args.fixed_windows,
        cache_dir=args.cache_dir or None,
        first_step=args.first_step,
    )
    if args.keep_norm:  # the initial policy's statistics, not those of the new data
        if cfg != init.cfg:
            raise SystemExit("--keep-norm trains the policy as it is: no new branch or layout")
        batcher = LatentBatcher.for_policy(ds, init, **kw)
        if ds.motion_cfg != init.motion_cfg:  # derived data: the policy takes its motion setting
            # the descriptors of another K, stride or scale have statistics of their own
            batcher.descriptor_stats = descriptor_stats(ds, args.data)
            print(
                f"the motion setting of {args.data}: K {k}, Delta {ds.motion_cfg.policy_stride}, "
                f"{ds.motion_cfg.scale_label} (was Delta {init.motion_cfg.policy_stride}, "
                f"{init.motion_cfg.scale_label}); its descriptor statistics"
            )
    else:
        batcher = LatentBatcher(ds, init.vae, cfg, **kw)
    cached = len(batcher.latents)
    if batcher.reused:
        print(f"latent cache: {batcher.reused} latents of episodes other datasets' caches hold")
    if args.warm_cache and args.fixed_windows:  # encode the fixed windows once, keep them
        from tqdm.auto import tqdm

        items = batcher.stream.global_items(0, batcher.stream.per_epoch)
        for i in tqdm(range(0, len(items), 64), desc="latent cache", unit="batch"):
            batcher.inputs(items[i : i + 64], args.variant)
        cached = save_new_latents(batcher, cached)
    if args.fresh_action:
        model = stages.build_policy_model(cfg, init.model.video.state_dict(), None)
    if args.action_ffn:  # more capacity, the same function to start from
        model = stages.widen_action_ffn(model, args.action_ffn, seed=args.seed)
    if args.direct_path:  # the mean chunk from the state and the token, the flow its residual
        model = stages.add_direct_path(model, args.direct_path, seed=args.seed)
    if args.direct_fit:  # fitted alone first, then fixed: the flow learns a residual that stays
        if not args.direct_path:
            raise SystemExit("--direct-fit fits the direct path: add --direct-path")
        rep = stages.fit_direct_path(model, batcher, steps=args.direct_fit, seed=args.seed)
        print(f"direct path fitted alone: {json.dumps(rep)}", flush=True)
        model.action.direct.requires_grad_(False)
    tcfg = train_config(args, warmup=max(1, args.steps // 20))
    t0 = time.time()
    stages.train_policy(
        batcher,
        args.out,
        tcfg,
        variant=args.variant,
        stage=args.stage,
        model=model,
        lambda_anneal_steps=max(1, args.steps // 8),
        lambda_aux=args.lambda_aux,
        teacher_noise=args.teacher_noise,
        teacher_blind_start=args.teacher_blind_start,
        gripper_weight=args.gripper_weight,
    )
    save_new_latents(batcher, cached)
    if init.hold_start:  # the initial policy's start rule travels with the weights
        trained = Policy.load(Path(args.out) / "policy").with_hold_start(init.hold_start)
        trained.save(Path(args.out) / "policy")
    print(f"trained {args.out} in {(time.time() - t0) / 60:.1f} min")


# the motion sweep's settings a trained policy can take: K2 / K8 through stages.convert_history
DERIVABLE = ("K2", "K8", "D2", "D8", "p95", "fixed")


def derive(args) -> None:
    """The dataset with its history flow recomputed under one setting of the motion sweep
    (``pipeline.sweep_settings`` around the data's own: history length K2 / K8, stride D2 /
    D8, rendering scale p95 or fixed at the data's mean p99 displacement); the episodes are
    linked. ``train --keep-norm`` on it gives the policy that setting (another K converts its
    weights, ``stages.convert_history``) and the new descriptor statistics. Resumable."""
    from dwamlib.dataset import DemoDataset, derive_motion
    from dwamlib.train.pipeline import default_fixed_scale, sweep_settings

    base = DemoDataset(args.data, "train")
    fixed = default_fixed_scale(descriptor_stats(base, args.data))
    mcfg = sweep_settings(base.motion_cfg, fixed)[args.setting]
    out = derive_motion(args.data, args.out, mcfg, workers=args.workers)
    print(
        f"{args.setting}: K {mcfg.history_count}, Delta {mcfg.policy_stride}, "
        f"{mcfg.scale_label} -> {args.out}: {out}"
    )


def sampler_fields(specs: list[str]) -> dict:
    """``field=value`` pairs -> sampler settings (ints stay ints)."""
    out = {}
    for spec in specs:
        k, v = spec.split("=", 1)
        out[k] = int(v) if v.lstrip("-").isdigit() else float(v)
    return out


def save_new_latents(batcher, cached: int) -> int:
    """Write ``batcher``'s latent cache where it has one and it holds more than the ``cached``
    entries it started with; returns the entries it holds now."""
    if batcher.cache_path is not None and len(batcher.latents) > cached:
        print(f"latent cache: {len(batcher.latents)} entries in {batcher.save_cache()}", flush=True)
    return len(batcher.latents)


def sampled(pols: dict[str, str], sampler: dict, out: str | Path) -> dict[str, str]:
    """``name -> folder`` of the policies to run: with sampler settings, each policy saved with
    them (the same weights, sampled otherwise) under ``out/policies/name``; without, as given."""
    if not sampler:
        return dict(pols)
    from dwamlib.policy import Policy
    from dwamlib.utils.checks import check_name

    return {
        n: str(
            Policy.load(f)
            .with_sampler(**sampler)
            .save(Path(out) / "policies" / check_name(n, "the policy name"), {"weights_from": f})
        )
        for n, f in pols.items()
    }


def add_sampler_argument(parser) -> None:
    parser.add_argument(
        "--sampler",
        action="append",
        default=[],
        help="field=value of Policy.SAMPLER_FIELDS, e.g. action_noise_scale=0.5, sampling_steps=20 "
        "(repeatable): the policies' weights, sampled otherwise",
    )


def evaluate(args) -> None:
    from dwamlib.eval import Protocol, success_table
    from dwamlib.eval.experiments.ablation import run_sync, strip

    source = dict(p.split("=", 1) for p in args.policy)
    sampler = sampler_fields(args.sampler)
    pols = sampled(source, sampler, args.out)
    protocol = Protocol(
        Path(args.out),
        trials=args.trials,
        max_seconds=args.max_seconds,
        workers=args.workers,
    )
    blocks = run_sync(
        {n: Path(p) for n, p in pols.items()},
        protocol,
        "levers.jsonl" if args.instructions == "held_out" else f"levers_{args.instructions}.jsonl",
        "levers",
        instructions=args.instructions,
    )
    print(success_table(blocks, "policy"))
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        for n, b in blocks.items():
            row = {"policy": n, "folder": source[n], "note": args.note, **strip(b)}
            row["levels"] = {k: strip(v) for k, v in b["levels"].items()}
            row["protocol"] = {"trials": args.trials, "max_seconds": args.max_seconds}
            if args.instructions != "held_out":
                row["protocol"]["instructions"] = args.instructions
            if sampler:
                row["sampler"] = sampler
            f.write(json.dumps(row) + "\n")


def grasp(args) -> None:
    """When and how far from the target each policy first shuts its gripper."""
    import torch

    from dwamlib.eval.diagnostics import grasp_timing
    from dwamlib.sim import TASKS
    from dwamlib.utils.io import atomic_write_json

    if not (args.policy or args.expert):
        raise SystemExit("lever.py grasp: give --policy NAME=FOLDER (repeatable) or --expert")
    torch.set_num_threads(1)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    if args.expert:  # the scripted expert's pace on the same trials, holding as hold200 does
        from dwamlib.eval.diagnostics import expert_approach

        results["expert"] = expert_approach(list(TASKS), seeds=args.seeds)
        print("expert", json.dumps(results["expert"]["median_approach_cm"]), flush=True)
        atomic_write_json(out, results)
    for spec in args.policy:
        n, folder = spec.split("=", 1)
        r = grasp_timing(
            folder, list(TASKS), seeds=args.seeds, max_seconds=args.max_seconds, truth=args.truth
        )
        if args.truth:
            r = {"truth": True, **r}
        results[n] = {"folder": folder, **r}
        print(n, json.dumps({k: v for k, v in r.items() if k != "trials"}), flush=True)
        atomic_write_json(out, results)


def token(args) -> None:
    """A token policy's closed-loop estimate error, and its success with the true target state
    (plus noise) in place of the estimate."""
    import torch

    from dwamlib.eval.diagnostics import target_norm_of, target_token_study
    from dwamlib.eval.experiments.visual import LEVEL1
    from dwamlib.policy import Policy
    from dwamlib.sim import TASKS
    from dwamlib.utils.io import atomic_write_json

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    sampler = sampler_fields(args.sampler)
    for spec in args.policy:
        n, folder = spec.split("=", 1)
        policy = Policy.load(folder).with_sampler(**sampler)
        if args.hold_start is not None:
            policy.with_hold_start(args.hold_start)
        try:
            norm = target_norm_of(policy)
        except ValueError:  # trained before policies recorded it: fit it on their data again
            from dwamlib.dataset import DemoDataset
            from dwamlib.train.data import LatentBatcher

            b = LatentBatcher(DemoDataset(args.data, "train"), policy.vae, policy.cfg)
            b.aux_targets([(0, 0)])
            norm = b.aux_norm
        noises = tuple(float(x) for x in args.noises.split(",") if x.strip())
        r = target_token_study(
            policy,
            list(TASKS) if args.tasks == "all" else list(LEVEL1),
            args.seeds,
            noises,
            target_norm=norm,
            max_seconds=args.max_seconds,
            partial=args.partial,
            near=args.near,
            visual_shift=args.visual_shift,
        )
        if args.visual_shift or args.tasks != "all":
            r = {"visual_shift": args.visual_shift, "tasks": args.tasks, **r}
        if sampler:
            r = {"sampler": sampler, **r}
        results[n] = {"folder": folder, **r}
        print(n, json.dumps(r), flush=True)
        atomic_write_json(out, results)


def estimator(args) -> None:
    """Rounds of on-policy data for a token policy's estimator: the policy drives new seeds,
    the simulator's truth labels each query, the estimator alone is fitted on all rounds so far."""
    import torch

    from dwamlib.policy import Policy
    from dwamlib.sim import TASKS
    from dwamlib.train.estimator import (
        ESTIMATOR_SEED_OFFSET,
        FIRST_QUERY_SEED_OFFSET,
        EstimatorRecords,
        collect,
        collect_ticks,
        first_query_items,
        grow,
        restart_pixel_branch,
    )
    from dwamlib.train.estimator import fit as fit_estimator
    from dwamlib.utils.io import atomic_write_json

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    policy, parts = Policy.load(args.policy), []
    if args.past and not args.pixels:
        raise SystemExit("--past feeds the pixel branch: add --pixels")
    if args.every_tick and args.visual_shift:
        raise SystemExit("--every-tick rollouts run in the plain scene: drop --visual-shift")
    if args.every_step and not args.data:
        raise SystemExit("--every-step picks the states of --data's demonstrations: add --data")
    if args.demo_first_queries and not args.data:
        raise SystemExit("--demo-first-queries reads --data's demonstrations: add --data")
    if args.every_step:  # thousands of episodes read in turn: keep the heap from fragmenting
        from dwamlib.utils.memory import pin_mmap_threshold

        pin_mmap_threshold()
    grown = {}
    if args.pixels:  # the estimator's pixel branch, zero-started: trained by the rounds alone
        grown.update(aux_target_pixels=True, aux_target_past=args.past)
    if args.no_state:  # the frame and pixel branches read the images alone
        grown.update(aux_target_state=False)
    if args.only_pixels:  # the pixel branch alone: the latent and frame branches go
        grown.update(aux_target_latents=False, aux_target_frame=False)
    if args.wrist:  # a zero-started branch on the wrist camera's frame beside the pixel branch
        grown.update(aux_target_wrist=True)
    if args.image_size:  # a new pixel branch on a finer head view
        grown.update(aux_target_image_size=(args.image_size, args.image_size))
    if grown:
        policy = grow(policy, **grown)
    if args.restart_pixels:
        restart_pixel_branch(policy)
    if args.hold_start is not None:  # it drives (and is saved) holding its start pose first
        policy.with_hold_start(args.hold_start)

    fit_kw = dict(  # every fit of the run: the prefit's and each round's
        steps=args.steps, lr=args.lr, shift=args.shift, jitter=args.jitter, only=args.fit_only
    )

    def rollout_records(recs):  # as the fit reads them
        if args.approach_only:  # before each gripper's first close
            recs = recs.before_first_close(policy.state_norm)
        return recs.for_estimator(policy.cfg)

    for extra in args.records:  # earlier rounds' records join every fit
        parts.append(rollout_records(EstimatorRecords.load(extra)))
    if args.first_queries:  # new seeds' first queries alone: cheap, and no policy's drift
        seeds = range(FIRST_QUERY_SEED_OFFSET, FIRST_QUERY_SEED_OFFSET + args.first_queries)
        firsts = kept_first_queries(policy, seeds, out / "first_queries.safetensors")
        parts.append(rollout_records(firsts))
        print(f"{len(firsts)} first queries of new seeds", flush=True)
    demos = None
    if args.data:  # the training windows beside the rollouts (cached latents: fast)
        from dwamlib.dataset import DemoDataset
        from dwamlib.train.data import LatentBatcher
        from dwamlib.train.estimator import from_batcher

        ds = DemoDataset(args.data, "train")
        try:
            have = tuple(ds.manifest.get("image_size", (0, 0)))
            policy.cfg.check_frames(have, args.data, data=args.data)
        except ValueError as err:
            raise SystemExit(str(err)) from None
        b = LatentBatcher.for_policy(
            ds,
            policy,
            windows_per_episode=args.windows,
            resample_windows=False,
            cache_dir=args.cache_dir,
        )
        if b.aux_norm is None:  # the windows' truth must be standardised as the policy's
            raise SystemExit(f"{args.policy} records no target normaliser (meta['aux_norm'])")
        cached = len(b.latents)
        if args.every_step and (policy.cfg.aux_target_latents or policy.cfg.aux_target_frame):
            raise SystemExit(
                "--every-step is for an estimator of the pixels alone (its records need no "
                "VAE): this one reads latents"
            )
        items = b.stream.sampler.every_step(args.every_step) if args.every_step else None
        demos = from_batcher(b, items).for_estimator(policy.cfg)
        print(f"{len(demos)} demonstrated states beside the rollouts", flush=True)
        if args.demo_first_queries:  # every demonstration's first query
            try:
                items = first_query_items(ds, policy.hold_start)
            except ValueError as err:
                raise SystemExit(str(err)) from None
            parts.append(from_batcher(b, items).for_estimator(policy.cfg))
            print(f"{len(ds)} demonstrations' first queries", flush=True)
        save_new_latents(b, cached)  # the next fit on these windows reads them, not encodes
    if args.prefit:  # the demonstrations and earlier records alone, before any rollout
        folder = out / "prefit" / "policy"
        if folder.exists():
            policy = Policy.load(folder)
        else:
            if demos is None and not parts:
                raise SystemExit("--prefit fits on --data or --records: give one")
            pool = EstimatorRecords.cat(parts + ([demos] if demos is not None else []))
            rep = fit_estimator(policy, pool, **fit_kw)
            policy.save(folder, {"estimator_round": -1, "estimator_from": args.policy})
            report["prefit"] = {k: v for k, v in rep.items() if k != "losses"}
            print("prefit", json.dumps(report["prefit"]), flush=True)
            atomic_write_json(report_path, report)
    for r in range(args.rounds):
        folder, recs_path = out / f"round{r}" / "policy", out / f"records{r}.safetensors"
        if folder.exists() and recs_path.exists():  # done before: resume after it
            policy = Policy.load(folder)
            parts.append(rollout_records(EstimatorRecords.load(recs_path)))
            continue
        first = (args.first_seed or ESTIMATOR_SEED_OFFSET) + r * args.seeds
        if recs_path.exists():  # collected before the fit was cut short: fit on them
            recs = EstimatorRecords.load(recs_path)
            info = report.get(f"rollouts{r}", {})
        else:
            seeds = range(first, first + args.seeds)
            if args.every_tick:  # records between the queries too (pixels-only estimators)
                recs, info = collect_ticks(policy, list(TASKS), seeds, stride=args.every_tick)
            else:
                recs, info = collect(policy, list(TASKS), seeds, visual_shift=args.visual_shift)
            recs.save(recs_path)
            report[f"rollouts{r}"] = info
            atomic_write_json(report_path, report)
        parts.append(rollout_records(recs))
        pool = EstimatorRecords.cat(parts + ([demos] if demos is not None else []))
        rep = fit_estimator(policy, pool, **fit_kw)
        policy.save(folder, {"estimator_round": r, "estimator_from": args.policy})
        report[str(r)] = {"rollouts": info, **{k: v for k, v in rep.items() if k != "losses"}}
        print(r, json.dumps(report[str(r)]), flush=True)
        atomic_write_json(report_path, report)


def kept_first_queries(policy, seeds, path: Path):
    """The first queries of ``seeds`` on every task (train.estimator.first_queries), read from
    ``path`` when a run before kept them there, else collected and kept."""
    from dwamlib.sim import TASKS
    from dwamlib.train.estimator import EstimatorRecords, first_queries

    if path.exists():
        return EstimatorRecords.load(path)
    recs = first_queries(policy, list(TASKS), seeds)
    recs.save(path)
    return recs


def first_look(args) -> None:
    """How well the estimator can read the target at the first query after a look of each
    --holds s: fine-tuned on the first queries alone of --seeds new seeds per task, scored on
    --test-seeds others; the arm holds its start pose until then, so those states are every
    policy's (train.estimator.first_queries). Records are kept in --records-dir per look."""
    import torch

    from dwamlib.policy import Policy
    from dwamlib.train.estimator import FIRST_QUERY_SEED_OFFSET, record_errors
    from dwamlib.train.estimator import fit as fit_estimator
    from dwamlib.utils.io import atomic_write_json

    torch.set_num_threads(args.threads)
    out, cache = Path(args.out), Path(args.records_dir)
    results = json.loads(out.read_text()) if out.exists() else {}
    train_seeds = range(FIRST_QUERY_SEED_OFFSET, FIRST_QUERY_SEED_OFFSET + args.seeds)
    test_seeds = range(args.test_first, args.test_first + args.test_seeds)
    if set(train_seeds) & set(test_seeds):
        raise SystemExit(f"--test-first {args.test_first} overlaps the fit's seeds {train_seeds}")
    for hold in (float(h) for h in args.holds.split(",")):
        policy = Policy.load(args.policy).with_hold_start(hold)
        train, test = (  # the look's first queries, kept
            kept_first_queries(policy, seeds, cache / f"{kind}_h{hold:g}.safetensors")
            for kind, seeds in (("train", train_seeds), ("test", test_seeds))
        )
        before = record_errors(policy, test)
        rep = fit_estimator(policy, train.for_estimator(policy.cfg), steps=args.steps)
        results[f"{hold:g}"] = {
            "policy": args.policy,
            "fit_records": len(train),
            "steps": args.steps,
            "before": before,
            "after": record_errors(policy, test),
            **{k: v for k, v in rep.items() if k != "losses"},
        }
        print(f"look {hold:g} s", json.dumps(results[f"{hold:g}"]), flush=True)
        atomic_write_json(out, results)


def transplant(args) -> None:
    """--policy's action and video experts with --estimator's target estimator (its branches,
    e.g. a 128 px pixel branch, and weights; ``estimator.transplant_estimator``), saved to
    --out: which estimator feeds which action expert, measured by ``eval``. The two must share
    the variant and the state and target normalisation (``train --keep-norm`` along a chain)."""
    from dwamlib.policy import Policy
    from dwamlib.train.estimator import transplant_estimator

    policy = transplant_estimator(Policy.load(args.policy), Policy.load(args.estimator))
    policy.save(args.out)
    print(f"{args.policy} with the estimator of {args.estimator} -> {args.out}")


def relabel(args) -> None:
    """On-policy relabelling of the actions (DAgger): the policy drives new seeds as in
    evaluation, the re-planning expert labels every step (holding where the demonstrations
    hold), merged with the demonstrations of --data into --out. With --takeover K the policy
    drives until tick K and the expert from there (the windows start at K: the expert's own
    continuation from the policy's state)."""
    import torch

    from dwamlib.dataset.relabel import merge_relabelled
    from dwamlib.sim import TASKS

    torch.set_num_threads(1)
    summary = merge_relabelled(
        args.data,
        args.policy,
        list(TASKS),
        args.episodes,
        args.out,
        seed_offset=args.seed_offset,
        workers=args.workers,
        max_seconds=args.max_seconds,
        takeover=args.takeover,
    )
    print(json.dumps(summary), flush=True)


def fit(args) -> None:
    """Open-loop error on training and validation windows: does the policy under- or overfit?"""
    import torch

    from dwamlib.eval.diagnostics import open_loop_error, reference_open_loop_error
    from dwamlib.eval.rollout import is_reference, load_any_policy
    from dwamlib.utils.io import atomic_write_json

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    for spec in args.policy:
        n, folder = spec.split("=", 1)
        policy = load_any_policy(folder)
        sampler = sampler_fields(args.sampler)
        if is_reference(folder):  # a deterministic regressor on the same windows
            if sampler or args.truth:
                raise SystemExit(f"{folder} is a reference: --sampler and --truth do not apply")
            rows = {
                s: reference_open_loop_error(
                    policy, args.data, s, args.windows, first_step=args.first_step
                )
                for s in args.splits
            }
        else:
            policy.with_sampler(**sampler)
            rows = {
                s: open_loop_error(
                    policy,
                    args.data,
                    s,
                    args.windows,
                    truth=args.truth,
                    first_step=args.first_step,
                )
                for s in args.splits
            }
        results[n] = {"folder": folder, "data": args.data, **rows}
        if sampler:
            results[n]["sampler"] = sampler
        print(n, json.dumps(rows), flush=True)
        atomic_write_json(out, results)


def reference(args) -> None:
    """Train a reference policy on a dataset, on every step or on the fixed windows a policy
    trained with ``--fixed-windows --windows k`` sees, with a chosen number of steps and batch
    (is the action expert's gap to the references one of data, of samples or of network?)."""
    import torch

    from dwamlib.baselines import train_reference

    torch.set_num_threads(args.threads)
    cfg = train_config(args, warmup=min(100, args.steps // 10))
    policy = train_reference(
        args.name,
        args.data,
        args.out,
        cfg,
        windows_per_episode=args.windows or None,
        first_step=args.first_step,
    )
    if args.hold_start:  # it watches first, as the policies of hold200 do
        policy.with_hold_start(args.hold_start).save(Path(args.out) / "policy")
    print(f"{args.out}/policy: {json.dumps(policy.meta.get('train', {}))}", flush=True)


def table(args) -> None:
    """The newest row of every policy in ``--log`` as a markdown table (``--out`` .md); with
    ``--summary``, the rows into that summary.json ("levers", "references"), the ablation under
    L18's recipe (``RECIPE_ROWS``: "ablation_recipe", and ``ablation_recipe.md`` beside
    ``--out``), the RGB control under it (``RGB_ROWS``: "rgb_control_recipe", its .md) and the
    motion sweep under it (``SWEEP_ROWS``: "sweep_recipe", its .md, once a setting beside the
    base is measured)."""
    from dwamlib.eval.tables import MS, SR, TRIALS, Column, name
    from dwamlib.eval.tables import table as md_table
    from dwamlib.utils.io import atomic_write_text

    rows = {}
    for line in Path(args.log).read_text().splitlines():
        r = json.loads(line)
        rows[r["policy"]] = r
    text = md_table(rows, [name("policy"), SR, TRIALS, MS, Column("what", lambda _, b: b["note"])])
    if args.out:
        atomic_write_text(Path(args.out), text + "\n")
    if args.summary:  # the lever rows and the references beside the other experiments
        from dwamlib.baselines import REFERENCES
        from dwamlib.utils.io import atomic_write_json

        path = Path(args.summary)
        summary = json.loads(path.read_text())
        keep = ("successes", "trials", "sr", "sr_ci95", "ms", "note")
        summary["levers"] = {n: {k: r[k] for k in keep} for n, r in rows.items()}
        summary["references"] = {n: {k: rows[n][k] for k in keep} for n in REFERENCES if n in rows}
        from dwamlib.eval.experiments.ablation import paper_column
        from dwamlib.eval.tables import success_table

        blocks = (
            ("ablation_recipe", RECIPE_ROWS, "variant"),
            ("rgb_control_recipe", RGB_ROWS, "variant"),
            ("sweep_recipe", SWEEP_ROWS, "setting"),
        )
        for block, names, label in blocks:
            recipe = {v: rows[r] for v, r in names.items() if r in rows}
            if block == "sweep_recipe" and set(recipe) <= {"base"}:
                recipe = {}  # no setting measured beside the base
            summary.pop(block, None)
            if recipe:  # the paper's tables, on the competent policies
                summary[block] = {
                    v: {**{k: r[k] for k in keep}, "row": names[v], "levels": r["levels"]}
                    for v, r in recipe.items()
                }
                md = success_table(recipe, label, paper_column(recipe))
                if args.out:
                    atomic_write_text(Path(args.out).with_name(f"{block}.md"), md + "\n")
                print(md)
        summary["meta"]["levers_protocol"] = (
            f"12 tasks x {LEVER_TRIALS} seeds (10000..), held-out instructions, frozen clock, "
            f"sync execution, {LEVER_SECONDS:g} s episode cap; references trained on 200 "
            "demonstrations per task (runs/levers/demos200)"
        )
        atomic_write_json(path, summary)
    print(text)


def keep_results(path: str | Path, entries: dict, protocol: dict | None = None) -> dict:
    """Merge ``entries`` into the results JSON at ``path`` (the entries of earlier runs stay;
    ``protocol``, if given, replaces the file's "protocol"), write it atomically, and return
    every entry but the protocol: this run's and the earlier ones."""
    from dwamlib.utils.io import atomic_write_json

    path = Path(path)
    kept = json.loads(path.read_text()) if path.exists() else {}
    kept.update(entries)
    if protocol is not None:
        kept["protocol"] = protocol
    atomic_write_json(path, kept)
    return {n: v for n, v in kept.items() if n != "protocol"}


def execution(args) -> None:
    """The execution ablation (``dwamlib.eval.experiments.execution``) on one lever policy: the
    realtime clock, an injected latency, the lever protocol's seeds, instructions and 8 s cap."""
    from dwamlib.eval import Protocol
    from dwamlib.eval.experiments.execution import execution_ablation, summary
    from dwamlib.eval.experiments.execution import table as execution_table

    name, folder = args.policy.split("=", 1)
    sampler = sampler_fields(args.sampler)
    protocol = Protocol(
        Path(args.out),
        trials=args.trials,
        max_seconds=args.max_seconds,
        workers=args.workers,
        latency=args.latency,
    )
    res = execution_ablation(
        sampled({name: folder}, sampler, args.out)[name],
        protocol,
        executions=tuple(args.executions.split(",")),
        guided_cost=args.guided_cost,
    )
    print(execution_table(res["execution"]))
    entry = {
        "policy": folder,
        **({"sampler": sampler} if sampler else {}),
        "latency": args.latency,
        "trials_per_task": args.trials,
        "max_seconds": args.max_seconds,
        "guided_cost": res["guided_cost"],
        "execution": summary(res["execution"])["execution"],
    }
    keep_results(args.results, {f"{name}@{args.latency:g}s": entry})


def latency(args) -> None:
    """The latency study (``dwamlib.eval.experiments.latency``) on lever policies and
    references: the realtime clock at each injected latency, synchronous execution and RTC (a
    reference policy synchronously alone), the lever protocol's seeds, instructions and cap."""
    from dwamlib.eval import Protocol
    from dwamlib.eval.experiments.latency import EXECUTIONS, figure, run
    from dwamlib.eval.experiments.latency import table as latency_table

    policies = dict(p.split("=", 1) for p in args.policy)
    sampler = sampler_fields(args.sampler)
    run_as = sampled(policies, sampler, args.out)
    lats = tuple(float(x) for x in args.latencies.split(","))
    protocol = Protocol(
        Path(args.out),
        trials=args.trials,
        max_seconds=args.max_seconds,
        workers=args.workers,
        latencies=lats,
    )
    res = run(protocol, {n: Path(f) for n, f in run_as.items()})  # references: sync alone
    print(latency_table(res))
    s = {"sampler": sampler} if sampler else {}
    kept = keep_results(
        args.results,
        {n: {"policy": policies[n], **s, "trials_per_task": args.trials, **res[n]} for n in res},
        {"trials_per_task": args.trials, "max_seconds": args.max_seconds},
    )  # every policy's curves, this run's and the earlier ones, in one figure
    curves = {n: {e: v[e] for e in EXECUTIONS if e in v} for n, v in kept.items()}
    figure(curves).savefig(Path(args.results).with_suffix(".png"), dpi=120, bbox_inches="tight")


def visual(args) -> None:
    """The visual shifts (``dwamlib.eval.experiments.visual``) on lever policies: each shift of
    background, object colour and lighting beside the unshifted scene, the synchronous protocol
    on the lever protocol's seeds, instructions and cap (the level-1 tasks, as ``reproduce``,
    unless ``--tasks all``)."""
    from dwamlib.eval import Protocol
    from dwamlib.eval.experiments.visual import LEVEL1, run
    from dwamlib.eval.experiments.visual import table as visual_table
    from dwamlib.sim.tasks import TASKS
    from dwamlib.utils.io import atomic_write_text

    policies = dict(p.split("=", 1) for p in args.policy)
    sampler = sampler_fields(args.sampler)
    tasks = tuple(TASKS) if args.tasks == "all" else LEVEL1
    protocol = Protocol(
        Path(args.out),
        tasks=tasks,
        trials=args.trials,
        max_seconds=args.max_seconds,
        workers=args.workers,
    )
    res = run(protocol, {n: Path(f) for n, f in sampled(policies, sampler, args.out).items()})
    run_protocol = {"tasks": list(tasks), "trials_per_task": args.trials}
    s = {"sampler": sampler} if sampler else {}
    kept = keep_results(
        args.results,
        {n: {"policy": policies[n], **s, **run_protocol, **res[n]} for n in res},
        {**run_protocol, "max_seconds": args.max_seconds},  # this run's
    )
    md = visual_table(kept)
    atomic_write_text(Path(args.results).with_suffix(".md"), md + "\n")
    print(md)


COMMANDS = {
    "reference": reference,
    "estimator": estimator,
    "execution": execution,
    "latency": latency,
    "visual": visual,
    "train": train,
    "eval": evaluate,
    "table": table,
    "fit": fit,
    "grasp": grasp,
    "token": token,
    "derive": derive,
    "relabel": relabel,
    "transplant": transplant,
    "first-look": first_look,
}


def parser() -> argparse.ArgumentParser:
    """The command line of every lever command (``main`` runs one; the recipe scripts' calls
    are checked against it by the tests)."""
    from dwamlib.choices import (  # the owners' own names
        ESTIMATOR_BRANCH_NAMES,
        RANDOMISED,
        SCENE_CHOICES,
    )
    from dwamlib.dataset.relabel import RELABEL_SEED_OFFSET

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("token", help=token.__doc__)
    k.add_argument("--policy", action="append", required=True, help="name=folder")
    k.add_argument("--data", help="the training data (for a policy without its aux_norm)")
    k.add_argument("--seeds", type=int, default=LEVER_TRIALS)
    k.add_argument("--noises", default="0,0.1,0.2,0.3", help="oracle noise levels (standardised)")
    k.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    k.add_argument("--threads", type=int, default=2)
    k.add_argument("--out", default="results/target_token.json")
    k.add_argument("--tasks", choices=("all", "level1"), default="all")
    k.add_argument(
        "--visual-shift",
        choices=SCENE_CHOICES,
        help="run the study in shifted scenes (the visual experiment's shifts)",
    )
    k.add_argument(
        "--partial",
        action="store_true",
        help="also the estimate with the true position, and with the true velocity, in its place",
    )
    k.add_argument(
        "--near",
        type=float,
        default=None,
        metavar="M",
        help="also the truth in the token at the queries whose target lies within M m of the grip "
        "point alone, and beyond it alone",
    )
    k.add_argument(
        "--hold-start",
        type=float,
        help="the policies first hold their start pose this many s (Policy.with_hold_start)",
    )
    add_sampler_argument(k)
    rl = sub.add_parser("relabel", help=relabel.__doc__)
    rl.add_argument("--policy", required=True, help="the policy folder that drives")
    rl.add_argument("--data", required=True, help="the demonstrations the rollouts join")
    rl.add_argument("--out", required=True)
    rl.add_argument("--episodes", type=int, default=20, help="rollouts per task")
    rl.add_argument("--seed-offset", type=int, default=RELABEL_SEED_OFFSET)
    rl.add_argument("--workers", type=int, default=2)
    rl.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    rl.add_argument(
        "--takeover",
        type=int,
        help="the expert drives from this tick on (e.g. 24: the policy's second query after a "
        "0.4 s hold); the episode's windows start there",
    )
    fl = sub.add_parser("first-look", help=first_look.__doc__)
    fl.add_argument("--policy", required=True, help="a token policy folder")
    fl.add_argument("--holds", default="0.4,0.8", help="looks (s) before the first query")
    fl.add_argument("--seeds", type=int, default=200, help="new seeds per task for the fit")
    fl.add_argument("--test-seeds", type=int, default=20, help="seeds per task to score on")
    fl.add_argument("--test-first", type=int, default=30500, help="the first scoring seed")
    fl.add_argument("--steps", type=int, default=1500)
    fl.add_argument("--threads", type=int, default=2)
    fl.add_argument("--records-dir", default="runs/levers/first_look")
    fl.add_argument("--out", default="results/first_look.json")
    tp = sub.add_parser("transplant", help=transplant.__doc__)
    tp.add_argument("--policy", required=True, help="the policy folder whose action expert acts")
    tp.add_argument("--estimator", required=True, help="the policy folder whose estimator reads")
    tp.add_argument("--out", required=True)
    e = sub.add_parser("estimator", help=estimator.__doc__)
    e.add_argument("--policy", required=True, help="a token policy folder")
    e.add_argument("--out", required=True)
    e.add_argument("--rounds", type=int, default=2)
    e.add_argument("--seeds", type=int, default=20, help="new seeds per task and round")
    e.add_argument("--steps", type=int, default=1500)
    e.add_argument("--lr", type=float, default=1e-3)
    e.add_argument("--threads", type=int, default=2)
    e.add_argument("--data", help="also fit on this dataset's fixed training windows")
    e.add_argument("--windows", type=int, default=10, help="fixed windows per episode (--data)")
    e.add_argument(
        "--every-tick",
        type=int,
        metavar="STRIDE",
        help="record the rollouts every STRIDE ticks after the hold, not at the queries alone "
        "(an estimator of the pixels alone; train.estimator.collect_ticks)",
    )
    e.add_argument(
        "--approach-only",
        action="store_true",
        help="fit on the rollouts' records before each gripper first closes "
        "(EstimatorRecords.before_first_close)",
    )
    e.add_argument(
        "--every-step",
        type=int,
        metavar="STRIDE",
        help="with --data, every STRIDE-th demonstrated state instead of the fixed windows "
        "(an estimator of the pixels alone: no VAE, so all of them are cheap)",
    )
    e.add_argument("--cache-dir", default="runs/levers/latent_cache")
    e.add_argument(
        "--pixels",
        action="store_true",
        help="grow the estimator's pixel branch first (ModelConfig.aux_target_pixels)",
    )
    e.add_argument(
        "--past",
        action="store_true",
        help="the pixel branch also reads the K past head frames (ModelConfig.aux_target_past)",
    )
    e.add_argument("--shift", type=int, default=4, help="random-shift augmentation (pixels)")
    e.add_argument(
        "--wrist",
        action="store_true",
        help="grow a branch on the wrist camera's frame beside the pixel branch "
        "(ModelConfig.aux_target_wrist; --data must hold the wrist camera: python -m dwamlib "
        "rerender --add-camera wrist)",
    )
    e.add_argument(
        "--fit-only",
        default=None,
        choices=ESTIMATOR_BRANCH_NAMES,
        help="train that branch of the estimator alone, the others kept (fit(only=...)): e.g. "
        "a new --wrist branch on what the fitted ones leave over",
    )
    e.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        help="colour-jitter augmentation of the pixel branch's frames, this strength "
        "(utils.augment.colour_jitter; 0: none)",
    )
    e.add_argument(
        "--image-size",
        type=int,
        metavar="N",
        help="a new pixel branch on an N x N head view (ModelConfig.aux_target_image_size; the "
        "cameras render at N; --data must hold frames that fine: python -m dwamlib rerender)",
    )
    e.add_argument(
        "--restart-pixels",
        action="store_true",
        help="draw the pixel branch anew, silent (train.estimator.restart_pixel_branch): the "
        "control of a new branch on another view (--image-size)",
    )
    e.add_argument(
        "--prefit",
        action="store_true",
        help="fit on --data and --records alone before the first round's rollouts (a new "
        "branch is silent: its first rollouts would be driven blind)",
    )
    e.add_argument(
        "--visual-shift",
        choices=[RANDOMISED],
        help="drive the rollouts in randomised scenes (colours and lights per episode)",
    )
    e.add_argument(
        "--hold-start",
        type=float,
        help="the policy first holds its start pose for this many s (Policy.with_hold_start)",
    )
    e.add_argument(
        "--records",
        action="append",
        default=[],
        help="records of earlier rounds (records*.safetensors) to fit on too; repeatable",
    )
    e.add_argument("--first-seed", type=int, help="the first round's first seed (default 20000)")
    e.add_argument(
        "--first-queries",
        type=int,
        default=0,
        metavar="N",
        help="N new seeds per task (from 30000) whose first query alone joins every fit "
        "(train.estimator.first_queries: the arm holds until then, so it is cheap and every "
        "policy's); kept in OUT/first_queries.safetensors",
    )
    e.add_argument(
        "--demo-first-queries",
        action="store_true",
        help="with --data, every training demonstration's first query joins every fit too "
        "(train.estimator.first_query_items)",
    )
    e.add_argument(
        "--no-state",
        action="store_true",
        help="the frame and pixel branches read the images alone (ModelConfig.aux_target_state)",
    )
    e.add_argument(
        "--only-pixels",
        action="store_true",
        help="drop the latent and frame branches (ModelConfig.aux_target_latents)",
    )
    d = sub.add_parser("derive", help=derive.__doc__)
    d.add_argument("--data", required=True, help="a dataset from collect")
    d.add_argument("--setting", required=True, choices=DERIVABLE)
    d.add_argument("--out", required=True)
    d.add_argument("--workers", type=int, default=2)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True)
    t.add_argument("--init", required=True, help="a policy folder to start from")
    t.add_argument("--out", required=True)
    t.add_argument(
        "--variant",
        default=None,
        help="the variant to train (default: the initial policy's; another one is converted "
        "from its weights, stages.convert_variant)",
    )
    t.add_argument(
        "--no-past",
        action="store_true",
        help="the pixel estimator drops the past head frames (convert_variant(past=False)): "
        "motion only through the flow frames and kinematic tokens",
    )
    t.add_argument("--stage", type=int, choices=[2, 3], default=3)
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--lr", type=float, default=5e-4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument(
        "--ema",
        type=float,
        default=0.0,
        help="hand on an exponential moving average of the weights with this decay (e.g. "
        "0.999; TrainConfig.ema_decay); 0: the last weights",
    )
    t.add_argument("--fresh-action", action="store_true", help="a new action expert")
    t.add_argument(
        "--action-ffn",
        type=int,
        help="widen the action blocks' feed-forward layer to this many units, acting as before "
        "(stages.widen_action_ffn)",
    )
    t.add_argument(
        "--direct-path",
        type=int,
        help="add a direct path of this width from the state and the target token to the mean "
        "chunk, the flow modelling the residual, acting as before (stages.add_direct_path)",
    )
    t.add_argument(
        "--direct-fit",
        type=int,
        default=0,
        help="fit the direct path alone for this many steps first (batch 256, the true target; "
        "stages.fit_direct_path), then keep it fixed while the rest trains",
    )
    t.add_argument("--views", default=None, help="another camera layout, e.g. head,wrist")
    t.add_argument("--windows", type=int, default=10, help="windows per episode and epoch")
    t.add_argument(
        "--keep-norm",
        action="store_true",
        help="keep the initial policy's state, action, descriptor and target normalisation",
    )
    t.add_argument("--aux-target", action="store_true", help="add the auxiliary target-state head")
    t.add_argument("--lambda-aux", type=float, default=0.1, help="its loss weight")
    t.add_argument(
        "--teacher-noise",
        type=float,
        default=None,
        help="train the target token on the true target + N(0, s^2) (standardised) instead of "
        "its estimate (train_policy(teacher_noise=...))",
    )
    t.add_argument(
        "--teacher-blind-start",
        action="store_true",
        help="with --teacher-noise: the token's velocity is the estimate where the history is "
        "incomplete (train_policy(teacher_blind_start=True))",
    )
    t.add_argument(
        "--gripper-weight",
        type=float,
        default=1.0,
        help="the gripper channel's weight against each joint in the action loss "
        "(train_policy(gripper_weight=...))",
    )
    t.add_argument(
        "--aux-frame",
        action="store_true",
        help="the token's estimator also reads the current frame's own latent and the robot "
        "state (ModelConfig.aux_target_frame)",
    )
    t.add_argument(
        "--aux-mode",
        choices=("head", "token"),
        default="head",
        help="head: regressed from the state token; token: estimated from the condition "
        "latents and fed to the state token (ModelConfig.aux_target_mode)",
    )
    t.add_argument(
        "--first-step",
        type=int,
        default=0,
        help="windows from this step of each episode on (past hold200's 0.4 s start hold: 8)",
    )
    t.add_argument(
        "--fixed-windows",
        action="store_true",
        help="the same windows every epoch: the latent cache is complete after one epoch",
    )
    t.add_argument(
        "--warm-cache",
        action="store_true",
        help="with --fixed-windows: encode every window before training and save the cache",
    )
    t.add_argument(
        "--cache-dir",
        default="runs/levers/latent_cache",
        help="where the encoded windows are kept for later runs on the same data and VAE "
        "('' for none)",
    )
    e = sub.add_parser("eval")
    e.add_argument("--policy", action="append", required=True, help="name=folder")
    e.add_argument("--out", required=True)
    e.add_argument("--trials", type=int, default=LEVER_TRIALS)
    e.add_argument(
        "--instructions",
        choices=["held_out", "train"],
        default="held_out",
        help="the protocol's held-out phrasings, or the training ones (a diagnostic)",
    )
    e.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--log", default="results/levers.jsonl")
    e.add_argument("--note", default="")
    add_sampler_argument(e)
    gr = sub.add_parser("grasp", help="when and how far from the target the gripper first shuts")
    gr.add_argument("--policy", action="append", default=[], help="name=folder")
    gr.add_argument("--seeds", type=int, default=2, help="evaluation seeds per task")
    gr.add_argument(
        "--expert", action="store_true", help="also the scripted expert's approach (entry expert)"
    )
    gr.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    gr.add_argument("--out", default="results/grasp_timing.json")
    gr.add_argument(
        "--truth",
        action="store_true",
        help="a token policy reads the true target state in its token (its action expert alone)",
    )
    tb = sub.add_parser("table")
    x = sub.add_parser("execution", help=execution.__doc__)
    x.add_argument("--policy", required=True, help="name=folder")
    x.add_argument("--out", required=True, help="folder for the trials (a rerun resumes)")
    x.add_argument("--latency", type=float, default=0.1737, help="s injected per query")
    x.add_argument("--executions", default="sync,realcore,rtc,rtc_paper")
    x.add_argument(
        "--guided-cost",
        type=float,
        default=None,
        help="a guided query's latency over an unguided one (default: measured once, kept "
        "beside the trials); give an earlier run's to compare with it on a busy machine",
    )
    x.add_argument("--trials", type=int, default=LEVER_TRIALS, help="seeds per task")
    x.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    x.add_argument("--workers", type=int, default=2)
    x.add_argument("--results", default="results/execution_levers.json")
    add_sampler_argument(x)
    la = sub.add_parser("latency", help=latency.__doc__)
    la.add_argument("--policy", action="append", required=True, help="name=folder")
    la.add_argument("--out", required=True, help="folder for the trials (a rerun resumes)")
    la.add_argument("--latencies", default="0,0.1,0.2,0.4", help="s injected per query")
    la.add_argument("--trials", type=int, default=LEVER_TRIALS, help="seeds per task")
    la.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    la.add_argument("--workers", type=int, default=2)
    la.add_argument("--results", default="results/latency_levers.json")
    add_sampler_argument(la)
    vi = sub.add_parser("visual", help=visual.__doc__)
    vi.add_argument("--policy", action="append", required=True, help="name=folder")
    vi.add_argument("--out", required=True, help="folder for the trials (a rerun resumes)")
    vi.add_argument("--tasks", choices=("level1", "all"), default="level1")
    vi.add_argument("--trials", type=int, default=20, help="seeds per task")
    vi.add_argument("--max-seconds", type=float, default=LEVER_SECONDS)
    vi.add_argument("--workers", type=int, default=2)
    vi.add_argument("--results", default="results/visual_levers.json")
    add_sampler_argument(vi)
    r = sub.add_parser("reference", help=reference.__doc__)
    r.add_argument("--name", default="oracle_token", help="a reference of dwamlib.baselines")
    r.add_argument("--data", required=True)
    r.add_argument("--out", required=True, help="the run folder (its policy in OUT/policy)")
    r.add_argument("--windows", type=int, default=0, help="fixed windows per episode (0: all)")
    r.add_argument(
        "--first-step", type=int, default=0, help="samples from this step of each episode on"
    )
    r.add_argument(
        "--hold-start", type=float, default=0.0, help="the policy first holds its start pose (s)"
    )
    r.add_argument("--steps", type=int, default=4000)
    r.add_argument("--batch", type=int, default=256)
    r.add_argument("--lr", type=float, default=1e-3)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--threads", type=int, default=2)
    f = sub.add_parser("fit", help="open-loop error on training and validation windows")
    f.add_argument("--policy", action="append", required=True, help="name=folder")
    f.add_argument("--data", required=True)
    f.add_argument("--splits", nargs="+", default=["train", "validation"])
    f.add_argument("--windows", type=int, default=192)
    f.add_argument("--threads", type=int, default=2)
    f.add_argument(
        "--first-step", type=int, default=0, help="boundaries from this step of each episode on"
    )
    f.add_argument("--out", default="results/open_loop.json")
    f.add_argument("--sampler", action="append", default=[], help="as for eval")
    f.add_argument(
        "--truth", action="store_true", help="a token policy reading the true target (recorded)"
    )
    tb.add_argument("--log", default="results/levers.jsonl")
    tb.add_argument("--out", default="results/levers.md")
    tb.add_argument("--summary", default="", help="also write the rows into this summary.json")
    return p


def main() -> None:
    args = parser().parse_args()
    COMMANDS[args.cmd](args)


if __name__ == "__main__":
    main()
