"""Command line: ``python -m dwamlib <command>``.

demo                 the motion demo (two speeds, one picture) -> results/demo
collect              scripted-expert demonstrations -> a dataset folder
view                 the viser 3D viewer (live expert or a replay)
train                a training stage, --pipeline for all of them, --sweep per motion setting
deploy               a trained policy on the MuJoCo robot in real time (sync|realcore|rtc)
reproduce [--quick]  collect, train every stage and variant, run the experiments -> results/
experiment NAME      an experiment of the registry (ablation, execution, ...) on trained policies
bench motion|sim|latency|train|deploy   benchmarks that print measured numbers
"""

from __future__ import annotations

import argparse
import math
import sys

from dwamlib import quick_mode
from dwamlib.choices import (
    EXPERIMENT_NAMES,
    RANDOMISED,
    RECIPE_NAMES,
    SCENE_CHOICES,
    SHIFT_NAMES,
)
from dwamlib.rtc.contract import EXECUTIONS


def _number(kind, low: float, inclusive: bool):
    """An argparse type: a finite ``kind`` >= low (or > low), with an error naming the rule."""
    rule = f"{'>=' if inclusive else '>'} {low:g}"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {kind.__name__}") from None
        if not math.isfinite(v) or (v < low if inclusive else v <= low):
            raise argparse.ArgumentTypeError(f"must be a finite number {rule}, got {text!r}")
        return v

    parse.__name__ = f"{kind.__name__} {rule}"
    return parse


POSITIVE_INT = _number(int, 0, inclusive=False)
COUNT = _number(int, 0, inclusive=True)
POSITIVE = _number(float, 0, inclusive=False)
NON_NEGATIVE = _number(float, 0, inclusive=True)
SECONDS = NON_NEGATIVE


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m dwamlib",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the motion demo: scale invariance at two speeds")
    demo.add_argument("--out", default="results/demo", help="output folder (default %(default)s)")

    col = sub.add_parser("collect", help="record scripted-expert demonstrations")
    col.add_argument("--tasks", default="all", help="comma-separated task names, or 'all'")
    col.add_argument(
        "--episodes",
        type=POSITIVE_INT,
        default=None,
        help="episodes per task (default 40, 2 in quick mode)",
    )
    col.add_argument("--out", required=True, help="dataset folder (created; resumed if present)")
    col.add_argument(
        "--workers", type=POSITIVE_INT, default=None, help="processes (default: all cores)"
    )
    col.add_argument("--image-size", type=POSITIVE_INT, default=64, help="square camera resolution")
    col.add_argument("--cameras", default="head,side", help="comma-separated cameras")
    col.add_argument(
        "--trajectory", default=None, help="domino-1|2|3 instead of the task's carrier path"
    )
    col.add_argument("--seed-offset", type=COUNT, default=0, help="first seed")
    col.add_argument(
        "--hold-start",
        type=NON_NEGATIVE,
        default=0.0,
        help="s the expert first holds its start pose, watching the target (default 0)",
    )
    col.add_argument(
        "--base",
        default=None,
        help="a dataset recorded with the same settings whose episodes are linked in first",
    )
    col.add_argument(
        "--visual-shift",
        default=None,
        choices=SCENE_CHOICES,
        help=f"a scene shift ({', '.join(SHIFT_NAMES)}) or {RANDOMISED!r}: each episode's "
        "colours and lights drawn from its seed (default: the clean scene)",
    )

    rer = sub.add_parser(
        "rerender", help="a dataset's frames rendered again at another size, from its qpos"
    )
    rer.add_argument("--data", required=True, help="the dataset to re-render")
    rer.add_argument("--out", required=True, help="the new dataset's folder (resumed if present)")
    rer.add_argument("--image-size", type=POSITIVE_INT, default=None, help="square resolution")
    rer.add_argument("--cameras", default=None, help="comma-separated (default: the recorded)")
    rer.add_argument(
        "--add-camera",
        default=None,
        metavar="CAMERAS",
        help="comma-separated cameras the dataset did not record (e.g. wrist), rendered at its "
        "size beside its episodes, which stay as they are (dataset.rerender.add_cameras)",
    )
    rer.add_argument(
        "--workers", type=POSITIVE_INT, default=None, help="processes (default: all cores)"
    )

    exl = sub.add_parser(
        "export-lerobot", help="a dwamlib dataset as a LeRobotDataset v3.0 (dataset.lerobot)"
    )
    exl.add_argument("--data", required=True, help="the dwamlib dataset to export")
    exl.add_argument("--out", required=True, help="the v3.0 dataset's folder (must be new)")
    exl.add_argument(
        "--video", action="store_true", help="cameras as AV1 video (lossy) instead of PNG frames"
    )
    exl.add_argument("--successes-only", action="store_true", help="leave out the failed episodes")
    iml = sub.add_parser(
        "import-lerobot",
        help="a LeRobotDataset v3.0 (folder or Hub id) as a dwamlib dataset, flow recomputed",
    )
    iml.add_argument("--data", required=True, help="the v3.0 dataset: a folder or owner/name")
    iml.add_argument("--out", required=True, help="the dwamlib dataset's folder (must be new)")
    iml.add_argument(
        "--rename",
        default=None,
        metavar="OLD=NEW,...",
        help="rename cameras to the ones the model presets read (head, side): front=head",
    )
    iml.add_argument(
        "--camera", default=None, help="the camera the motion history reads (default: head)"
    )
    iml.add_argument(
        "--workers", type=POSITIVE_INT, default=None, help="processes (default: all cores)"
    )

    view = sub.add_parser("view", help="serve the viser 3D viewer on localhost")
    view.add_argument("--task", default="tt_cube")
    view.add_argument("--seed", type=int, default=0)
    view.add_argument("--episode", default=None, help="an episode .npz to replay")
    view.add_argument("--port", type=int, default=8080)
    view.add_argument(
        "--seconds",
        type=POSITIVE,
        default=None,
        help="stop after this long (default: run until Ctrl-C)",
    )

    tr = sub.add_parser(
        "train",
        help="a recipe (--recipe competent), a stage (vae, teacher, 1, 2, 3) or the pipeline",
    )
    tr.add_argument(
        "--recipe",
        choices=RECIPE_NAMES,
        default=None,
        help="build the policies from an empty checkout: demonstrations, every stage, the "
        "estimator, the inference settings (dwamlib.recipe; --quick: toy size)",
    )
    tr.add_argument(
        "--variants",
        default=None,
        help="with --recipe: comma-separated variants (default: the recipe's, full first)",
    )
    tr.add_argument(
        "--base",
        choices=["shipped", "train"],
        default=None,
        help="with --recipe: the VAE and teacher shipped in data/ (default) or trained here",
    )
    tr.add_argument("--data", default=None, help="a dataset folder from `collect`")
    tr.add_argument("--out", required=True, help="run folder (resumed if it exists)")
    tr.add_argument("--pipeline", action="store_true", help="every stage and variant in order")
    tr.add_argument(
        "--sweep",
        action="store_true",
        help="after --pipeline: the full variant per motion setting (K, Delta, scale)",
    )
    tr.add_argument("--stage", choices=["vae", "teacher", "1", "2", "3"], default=None)
    from dwamlib.model.config import DEFAULT_PRESET, trainable_presets

    tr.add_argument(
        "--preset",
        choices=trainable_presets(),
        default=DEFAULT_PRESET,
        help="the model size (dwamlib.model.config.PRESETS; default %(default)s)",
    )
    tr.add_argument(
        "--variant", default="full", help="static|flow_only|kinematic_only|full|rgb_history"
    )
    tr.add_argument(
        "--views",
        default="head",
        help="the camera layout, head view first: head | head,wrist | head,side | "
        "head,wrist,side (the others tiled below the head at half size; default %(default)s)",
    )
    tr.add_argument("--steps", type=POSITIVE_INT, default=None, help="override the stage's steps")
    tr.add_argument("--batch-size", type=POSITIVE_INT, default=None)
    tr.add_argument("--vae", default=None, help="the Stage-0a run folder (stages after it)")
    tr.add_argument("--teacher", default=None, help="the Stage-0b run folder (Stage 1)")
    tr.add_argument(
        "--init",
        default=None,
        help="Stage 2: the distill run folder; Stage 3: the Stage-2 run folder",
    )
    tr.add_argument(
        "--quick",
        action="store_true",
        default=quick_mode(),
        help="a few steps per stage (default on when DWAM_QUICK is set)",
    )

    dep = sub.add_parser("deploy", help="run a trained policy on the MuJoCo robot in real time")
    dep.add_argument(
        "--checkpoint", required=True, help="a policy folder (<run>/<variant>_s3/policy)"
    )
    dep.add_argument("--task", default="tt_cube")
    dep.add_argument(
        "--execution",
        choices=list(EXECUTIONS),
        default="rtc",
        help="how chunks are run: " + "; ".join(f"{k}: {v}" for k, v in EXECUTIONS.items()),
    )
    dep.add_argument(
        "--execution-horizon",
        type=POSITIVE_INT,
        default=None,
        help="s: request the next chunk with H - s actions left (default 6)",
    )
    dep.add_argument("--seconds", type=POSITIVE, default=15.0, help="episode length limit")
    dep.add_argument("--seed", type=int, default=0)
    dep.add_argument(
        "--clock",
        choices=["wall", "sim"],
        default="wall",
        help="wall: RealCore on the wall clock; sim: the simulator's clock",
    )
    dep.add_argument(
        "--latency", type=SECONDS, default=None, help="injected latency, s (--clock sim)"
    )
    dep.add_argument("--viewer", action="store_true", help="serve the viser viewer")
    dep.add_argument("--port", type=int, default=8080)
    dep.add_argument("--out", default=None, help="write the summary to this JSON file")

    rep = sub.add_parser("reproduce", help="collect, train, run the experiments, write results/")
    rep.add_argument(
        "--quick",
        action="store_true",
        default=quick_mode(),
        help="a few minutes end to end (default on when DWAM_QUICK is set)",
    )
    rep.add_argument("--work", default=None, help="data and runs (default runs/reproduce[_quick])")
    rep.add_argument("--results", default=None, help="default results (results/quick with --quick)")
    rep.add_argument(
        "--workers", type=POSITIVE_INT, default=None, help="processes (default: all cores)"
    )

    exp = sub.add_parser("experiment", help="one experiment on trained policies")
    exp.add_argument("name", choices=EXPERIMENT_NAMES)
    exp.add_argument("--runs", required=True, help="a pipeline run folder (<variant>_s3/policy)")
    exp.add_argument("--out", required=True, help="folder for <name>.json / .md and the trials")
    exp.add_argument("--trials", type=POSITIVE_INT, default=10, help="trials per task")
    exp.add_argument("--tasks", default="all", help="comma-separated task names, or 'all'")
    exp.add_argument(
        "--latency",
        type=SECONDS,
        default=None,
        help="execution: injected latency in s (default: the paper's 0.1737)",
    )
    exp.add_argument("--max-seconds", type=POSITIVE, default=None)
    exp.add_argument("--workers", type=POSITIVE_INT, default=None)

    bench = sub.add_parser("bench", help="benchmarks that print measured numbers")
    bench.add_argument(
        "name",
        choices=["motion", "sim", "latency", "train", "deploy", "gpu"],
        help="what to measure",
    )
    bench.add_argument(
        "--device", default=None, help="gpu: the torch device (default: cuda where there is one)"
    )
    bench.add_argument("--out", default="results/gpu.json", help="gpu: the results file")
    bench.add_argument("--queries", type=POSITIVE_INT, default=200, help="policy queries (latency)")
    bench.add_argument(
        "--paper-cpu",
        action="store_true",
        help="also time one forward of the paper configuration on the CPU (latency)",
    )
    bench.add_argument("--seeds", type=POSITIVE_INT, default=50, help="expert seeds per task (sim)")
    bench.add_argument(
        "--quick",
        action="store_true",
        default=quick_mode(),
        help="a few iterations only (default on when DWAM_QUICK is set)",
    )
    bench.add_argument("--frames", type=POSITIVE_INT, default=400, help="episode length (motion)")
    bench.add_argument("--size", type=POSITIVE_INT, default=128, help="camera resolution (motion)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "demo":
        from dwamlib import demo

        demo.run(args.out)
    elif args.command == "collect":
        from dwamlib.dataset import CollectConfig, collect
        from dwamlib.sim import TASKS

        tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
        episodes = args.episodes if args.episodes is not None else (2 if quick_mode() else 40)
        cfg = CollectConfig(
            image_size=(args.image_size, args.image_size),
            cameras=tuple(args.cameras.split(",")),
            trajectory=args.trajectory,
            hold_start=args.hold_start,
            visual_shift=args.visual_shift,
        )
        summary = collect(
            tasks,
            episodes,
            args.out,
            cfg=cfg,
            workers=args.workers,
            seed_offset=args.seed_offset,
            base=args.base,
        )
        print(
            f"{summary['episodes']} episodes in {summary['out']} ({summary['successes']} "
            f"successful; {summary['collected']} new, {summary['skipped']} already there)"
        )
    elif args.command == "rerender":
        from dwamlib.dataset.rerender import add_cameras, rerender_dataset

        if (args.add_camera is None) == (args.image_size is None):
            raise SystemExit("rerender: give --image-size (frames at a new size) or --add-camera")
        if args.add_camera is not None:
            if args.cameras is not None:
                raise SystemExit("rerender: --add-camera keeps the recorded cameras: no --cameras")
            summary = add_cameras(
                args.data, args.out, tuple(args.add_camera.split(",")), workers=args.workers
            )
        else:
            summary = rerender_dataset(
                args.data,
                args.out,
                (args.image_size, args.image_size),
                cameras=None if args.cameras is None else tuple(args.cameras.split(",")),
                workers=args.workers,
            )
        print(
            f"{summary['episodes']} episodes in {summary['out']} ({summary['rendered']} "
            "rendered now, the rest already there)"
        )
    elif args.command == "export-lerobot":
        from dwamlib.dataset.lerobot import export_lerobot

        s = export_lerobot(
            args.data, args.out, video=args.video, successes_only=args.successes_only
        )
        print(
            f"{s['episodes']} episodes ({s['frames']} frames, {s['tasks']} instructions, "
            f"cameras {', '.join(s['cameras'])}) written as a LeRobotDataset v3.0 in {s['out']}"
        )
    elif args.command == "import-lerobot":
        from dwamlib.dataset.lerobot import import_lerobot

        rename = {}
        for pair in (args.rename or "").split(",") if args.rename else []:
            old, sep, new = pair.partition("=")
            if not sep or not old or not new:
                raise SystemExit(f"import-lerobot: --rename takes OLD=NEW pairs, got {pair!r}")
            rename[old] = new
        s = import_lerobot(
            args.data, args.out, camera=args.camera, rename=rename, workers=args.workers
        )
        print(
            f"{s['episodes']} episodes ({s['frames']} frames, cameras {', '.join(s['cameras'])}; "
            f"history flow from {s['flow_camera']}) written as a dwamlib dataset in {s['out']}"
        )
    elif args.command == "train" and args.recipe is not None:
        from dwamlib.recipe import recipe_command

        recipe_command(args)
    elif args.command == "train":
        from dwamlib.train.cli import train_command

        train_command(args)
    elif args.command == "view":
        from dwamlib.viz.live import serve

        serve(args.task, seed=args.seed, episode=args.episode, port=args.port, seconds=args.seconds)
    elif args.command == "deploy":
        from dwamlib.eval.deploy import deploy, print_summary

        summary = deploy(
            args.checkpoint,
            args.task,
            execution=args.execution,
            execution_horizon=args.execution_horizon,
            seconds=args.seconds,
            seed=args.seed,
            clock=args.clock,
            latency=args.latency,
            viewer=args.viewer,
            port=args.port,
            out=args.out,
        )
        print_summary(summary)
    elif args.command == "reproduce":
        from dwamlib.eval.reproduce import reproduce

        tag = "_quick" if args.quick else ""
        reproduce(
            args.work or f"runs/reproduce{tag}",
            args.results or ("results/quick" if args.quick else "results"),
            quick=args.quick,
            workers=args.workers,
        )
    elif args.command == "experiment":
        from dwamlib.eval.reproduce import run_experiment

        run_experiment(
            args.name,
            args.runs,
            args.out,
            trials=args.trials,
            tasks=None if args.tasks == "all" else tuple(args.tasks.split(",")),
            workers=args.workers,
            max_seconds=args.max_seconds,
            latency=args.latency,
        )
    elif args.command == "bench":
        if args.name == "motion":
            from dwamlib.bench import motion

            motion.run(num_frames=args.frames, size=args.size, quick=args.quick)
        elif args.name == "sim":
            from dwamlib.bench import sim

            sim.run(seeds=args.seeds, quick=args.quick)
        elif args.name == "latency":
            from dwamlib.bench import latency

            latency.run(queries=args.queries, quick=args.quick, paper_cpu=args.paper_cpu)
        elif args.name == "train":
            from dwamlib.bench import train

            train.run(quick=args.quick)
        elif args.name == "deploy":
            from dwamlib.bench import deploy as bench_deploy

            bench_deploy.run(quick=args.quick)
        elif args.name == "gpu":
            from dwamlib.bench import gpu as bench_gpu

            bench_gpu.run(args.out, quick=args.quick, device=args.device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
