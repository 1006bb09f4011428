"""The experiments that mirror the paper's tables, and ``python -m dwamlib reproduce``.

Each experiment is a function that reads trained policies, runs resumable rollouts
(``dwamlib.eval.evaluate``) and returns a JSON-ready block; ``reproduce`` chains collection,
training and the experiments and writes ``results/summary.json``, a markdown table per experiment,
figures and a short report.

    ablation    the two motion paths: static, flow_only, kinematic_only, full on the 12 tasks,
                synchronous clock (the paper: 22.7 / 27.2 / 30.5 / 38.2 SR on DOMINO,
                25.0 / 36.25 / 40.0 / 46.67 in the real world)
    execution   synchronous vs RealCore vs RealCore + RTC under the realtime clock
    latency     success against injected inference latency, static and full, sync and RTC
    failures    the failure taxonomy over the failed ablation trials
    reconstruction   Stage-1 future-frame metrics (from the distillation run)
    query_latency    ms per query of the full policy, by part

Success rates are in percent with their Wilson 95 % interval and trial count.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dwamlib.eval.rollout import EvalConfig, evaluate, markdown_table, summarise
from dwamlib.model.config import VARIANTS
from dwamlib.sim.tasks import TASKS
from dwamlib.utils.io import atomic_write_json, atomic_write_text

PAPER_ABLATION = {  # SR %: (DOMINO, real world)
    "static": (22.7, 25.0),
    "flow_only": (27.2, 36.25),
    "kinematic_only": (30.5, 40.0),
    "full": (38.2, 46.67),
}
PAPER_LATENCY = 0.1737  # s per query on an RTX 5090 (paper)


RGB_PAIR = ("flow_only", "rgb_history")  # experiment 8: the control and what it replaces


def _paper_column(variants) -> dict[str, str]:
    return {v: f"{PAPER_ABLATION[v][0]} / {PAPER_ABLATION[v][1]}" for v in variants}


def _strip(block: dict) -> dict:
    keep = ("successes", "trials", "sr", "sr_ci95", "ms")
    return {k: block[k] for k in keep}


def ablation(
    policies: dict[str, Path],
    tasks,
    trials,
    work: Path,
    workers=None,
    max_seconds=None,
    *,
    file: str = "ablation.jsonl",
    desc: str = "ablation",
):
    """The ablation's protocol (synchronous clock and execution) on ``policies``; trials kept in
    ``work/file``. Returns (rows, summary)."""
    rows = evaluate(
        policies,
        tasks,
        trials,
        EvalConfig(clock="sync", execution="sync", max_seconds=max_seconds),
        out=work / file,
        workers=workers,
        desc=desc,
    )
    return rows, summarise(rows)


def execution(
    policy: Path, tasks, trials, work: Path, latency=PAPER_LATENCY, workers=None, max_seconds=None
):
    from dwamlib.deploy.ablation import execution_ablation

    res = execution_ablation(
        policy,
        tasks,
        trials,
        latency=latency,
        max_seconds=max_seconds,
        workers=workers,
        rows_file=work / "execution.jsonl",
    )
    return res["rows"], res["execution"]


def latency_study(
    policies: dict[str, Path], tasks, trials, latencies, work: Path, workers=None, max_seconds=None
):
    from dwamlib.deploy.ablation import guided_cost_of

    out = {}
    for name, folder in policies.items():
        cost = guided_cost_of(folder, work / f"latency_{name}.guided_cost.json")
        for e in ("sync", "rtc"):
            for lat in latencies:
                cfg = EvalConfig(
                    clock="realtime",
                    execution=e,
                    latency=lat,
                    max_seconds=max_seconds,
                    guided_cost=cost if e == "rtc" else None,
                )
                rows = evaluate(
                    {f"{name}/{e}/{lat}": folder},
                    tasks,
                    trials,
                    cfg,
                    out=work / "latency.jsonl",
                    workers=workers,
                    desc=f"latency {name} {e} {lat}",
                )
                b = summarise(rows)[f"{name}/{e}/{lat}"]
                out.setdefault(name, {}).setdefault(e, {})[str(lat)] = _strip(b)
    return out


SHIFTS = ("background", "object_color", "lighting")
LEVEL1 = tuple(t for t, spec in TASKS.items() if spec.level == 1)


def visual_shifts(
    policies: dict[str, Path], tasks, trials, work: Path, workers=None, max_seconds=None
) -> dict:
    """In-distribution and each visual shift (background, object colour, lighting) on the
    given tasks (the level-1 tasks in ``reproduce``): per policy the blocks, the OOD average
    and retention = OOD / ID, for the success rate and the manipulation score (None where the
    in-distribution value is 0)."""
    out = {}
    for name, folder in policies.items():
        res = {}
        for shift in (None, *SHIFTS):
            tag = f"{name}/{shift or 'id'}"
            rows = evaluate(
                {tag: folder},
                tasks,
                trials,
                EvalConfig(
                    clock="sync", execution="sync", visual_shift=shift, max_seconds=max_seconds
                ),
                out=work / "visual.jsonl",
                workers=workers,
                desc=f"visual {tag}",
            )
            res[shift or "id"] = _strip(summarise(rows)[tag])
        for key in ("sr", "ms"):
            ood = float(np.mean([res[s][key] for s in SHIFTS]))
            res[f"ood_{key}"] = ood
            res[f"retention_{key}"] = ood / res["id"][key] if res["id"][key] > 0 else None
        out[name] = res
    return out


def visual_table(study: dict) -> str:
    lines = [
        "| policy | ID SR % | "
        + " | ".join(f"{s} SR %" for s in SHIFTS)
        + " | OOD SR % | retention SR | ID MS | OOD MS | retention MS |",
        "|" + "---|" * (7 + len(SHIFTS)),
    ]
    for name, r in study.items():
        ret = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(
            f"| {name} | {r['id']['sr']:.1f} ({r['id']['successes']}/{r['id']['trials']}) | "
            + " | ".join(f"{r[s]['sr']:.1f}" for s in SHIFTS)
            + f" | {r['ood_sr']:.1f} | {ret(r['retention_sr'])} | {r['id']['ms']:.1f} | "
            f"{r['ood_ms']:.1f} | {ret(r['retention_ms'])} |"
        )
    return "\n".join(lines)


def rgb_control(
    policies: dict[str, Path], tasks, trials, work: Path, workers=None, max_seconds=None
) -> dict:
    """A control the paper does not run: ``rgb_history`` (the past head frames at the history
    endpoints in place of the flow renderings, same geometry, no kinematic tokens) against
    ``flow_only`` on the same seeds and protocol as the ablation (whose trials it reuses)."""
    _, blocks = ablation(policies, tasks, trials, work, workers, max_seconds, desc="rgb control")
    return {name: _strip(b) for name, b in blocks.items()}


SWEEP_GROUPS = {  # rows of the sensitivity table, each through the base setting
    "history length K": ("K2", "base", "K8"),
    "stride Delta": ("D2", "base", "D8"),
    "rendering scale": ("p95", "base", "fixed"),
}


def sweep_data_facts(data: Path) -> dict:
    """What a sweep setting's training data is: K, Delta, the rendering scale, and the share of
    history intervals that are valid over the training windows (short episodes and long
    histories leave the first ones before the episode's start), from the descriptor statistics'
    count of valid intervals (fitted on exactly those windows)."""
    from dwamlib.dataset import DemoDataset

    ds = DemoDataset(data, "train")
    m = ds.motion_cfg
    return {
        "K": m.history_count,
        "Delta": m.policy_stride,
        "scale": m.scale_label,
        "valid_intervals": ds.descriptor_stats.count / (m.history_count * ds.lengths().sum()),
    }


def history_sweep(
    policies: dict[str, Path],
    data: dict[str, Path],
    tasks,
    trials,
    work: Path,
    workers=None,
    max_seconds=None,
) -> dict:
    """Experiment 5: the full variant trained per motion setting (``run_motion_sweep``), on the
    ablation's protocol. Per setting: the success block and ``sweep_data_facts`` of its training
    data (``data`` maps a setting to its dataset)."""
    _, blocks = ablation(
        {f"sweep/{n}": p for n, p in policies.items()},
        tasks,
        trials,
        work,
        workers,
        max_seconds,
        file="sweep.jsonl",
        desc="motion sweep",
    )
    return {n: {**_strip(blocks[f"sweep/{n}"]), **sweep_data_facts(data[n])} for n in policies}


def sweep_table(sweep: dict) -> str:
    lines = [
        "| varied | setting | K | Delta | scale | SR % [95% CI] | successes / trials | MS | "
        "valid intervals |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for group, names in SWEEP_GROUPS.items():
        for n in names:
            if n not in sweep:
                continue
            b = sweep[n]
            lo, hi = b["sr_ci95"]
            lines.append(
                f"| {group} | {n} | {b['K']} | {b['Delta']} | {b['scale']} | "
                f"{b['sr']:.1f} [{lo:.1f}, {hi:.1f}] | {b['successes']} / {b['trials']} | "
                f"{b['ms']:.1f} | {100 * b['valid_intervals']:.0f} % |"
            )
    return "\n".join(lines)


def sweep_figure(sweep: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SWEEP_GROUPS), figsize=(10, 3.2), sharey=True)
    for ax, (group, names) in zip(axes, SWEEP_GROUPS.items(), strict=True):
        names = [n for n in names if n in sweep]
        x = np.arange(len(names))
        ms = [sweep[n]["ms"] for n in names]
        sr = [sweep[n]["sr"] for n in names]
        ax.bar(x - 0.2, ms, 0.4, label="manipulation score")
        ax.bar(x + 0.2, sr, 0.4, label="success rate %")
        ax.set_xticks(x, names)
        ax.set_title(group, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.suptitle("full variant per motion setting (synchronous clock)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def query_latency(policy: Path, queries: int) -> dict:
    """ms per query by part over ``queries`` queries of the full policy driving the robot, a
    query every 4 control steps (2 threads, after 3 warm-up queries)."""
    import torch

    from dwamlib.eval.rollout import EVAL_SEED_OFFSET
    from dwamlib.policy import Policy
    from dwamlib.sim import make_env

    torch.set_num_threads(2)
    pol = Policy.load(policy)
    env = make_env("tt_cube", cameras=(pol.camera,))
    parts = {k: [] for k in ("motion", "vae", "text", "denoise", "total")}
    seed, n = EVAL_SEED_OFFSET, -3
    while n < queries:
        obs, hist, k = env.reset(seed), pol.new_history(), 0
        while not env.done and n < queries:
            hist.push(obs.images[pol.camera], obs.time)
            if k % 4 == 0:
                chunk = pol(obs.images, obs.state, hist, obs.instruction)
                n += 1
                if n > 0:
                    for key in parts:
                        parts[key].append(getattr(pol.timing, key))
            obs, _ = env.step(chunk[k % 4])
            k += 1
        seed += 1
    env.close()
    out = {
        k: {"mean_ms": float(np.mean(v)), "p95_ms": float(np.percentile(v, 95))}
        for k, v in parts.items()
    }
    return out | {"queries": queries}


# --------------------------------------------------------------------------------------------
# figures and tables
# --------------------------------------------------------------------------------------------


def ablation_figure(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [v for v in VARIANTS if v in summary]
    sr = [summary[v]["sr"] for v in names]
    err = np.array(
        [
            [summary[v]["sr"] - summary[v]["sr_ci95"][0] for v in names],
            [summary[v]["sr_ci95"][1] - summary[v]["sr"] for v in names],
        ]
    )
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    ax.bar(x - 0.2, sr, 0.4, yerr=err, capsize=4, label="dwamlib tiny (sim, 95% CI)")
    ax.bar(x + 0.2, [PAPER_ABLATION[v][0] for v in names], 0.4, alpha=0.6, label="paper, DOMINO")
    ax.set_xticks(x, names)
    ax.set(ylabel="success rate %", title="ablation of the two motion paths")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def latency_figure(study: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for name, modes in study.items():
        for e, pts in modes.items():
            lat = sorted(pts, key=float)
            ax.errorbar(
                [1e3 * float(v) for v in lat],
                [pts[v]["sr"] for v in lat],
                yerr=np.array(
                    [
                        [pts[v]["sr"] - pts[v]["sr_ci95"][0] for v in lat],
                        [pts[v]["sr_ci95"][1] - pts[v]["sr"] for v in lat],
                    ]
                ),
                marker="o",
                capsize=3,
                label=f"{name}, {e}",
            )
    ax.set(
        xlabel="injected inference latency (ms)",
        ylabel="success rate %",
        title="success against latency (realtime clock)",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# reproduce
# --------------------------------------------------------------------------------------------


@dataclass
class ReproduceConfig:
    episodes: int = 40  # per task
    ablation_trials: int = 10  # per task and variant
    execution_trials: int = 5
    latency_trials: int = 3
    latencies: tuple[float, ...] = (0.0, 0.1, 0.2, 0.4)
    latency_tasks: tuple[str, ...] = ("line_cube", "line_car", "tt_cube", "complex_cube_a")
    visual_trials: int = 10
    sweep_trials: int = 5  # per task and motion setting
    sweep_tasks: tuple[str, ...] = field(default_factory=lambda: tuple(TASKS))
    query_latency_queries: int = 1000
    max_seconds: float | None = None
    tasks: tuple[str, ...] = field(default_factory=lambda: tuple(TASKS))

    @classmethod
    def quick(cls) -> ReproduceConfig:
        return cls(
            episodes=2,
            ablation_trials=1,
            execution_trials=1,
            latency_trials=1,
            latencies=(0.0, 0.2),
            latency_tasks=("line_cube",),
            query_latency_queries=20,
            visual_trials=1,
            sweep_trials=1,
            sweep_tasks=("line_cube",),
            max_seconds=6.0,
        )


def reproduce(
    work: str | Path = "runs/reproduce",
    results: str | Path = "results",
    quick: bool = False,
    workers: int | None = None,
) -> dict:
    """Collect, train every stage and variant, run the experiments, write ``results`` and ship
    the checkpoints (``data/``; with ``quick`` under ``work/data`` so that a quick run never
    replaces them). Every step resumes: rerun the command after an interruption."""
    from dwamlib.dataset import CollectConfig, collect
    from dwamlib.train.pipeline import (
        PipelineConfig,
        load_sweep,
        policy_dirs,
        run_motion_sweep,
        run_pipeline,
    )

    cfg = ReproduceConfig.quick() if quick else ReproduceConfig()
    work, results = Path(work), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    timings = {}
    print(f"== 1/4 collect ({cfg.episodes} episodes x {len(cfg.tasks)} tasks) -> {work}/demos")
    collect(list(cfg.tasks), cfg.episodes, work / "demos", cfg=CollectConfig(), workers=workers)
    timings["collect_s"] = time.time() - t0
    print("== 2/4 train every stage and variant")
    t1 = time.time()
    pcfg = PipelineConfig.quick() if quick else PipelineConfig()
    run_pipeline(work / "demos", work / "runs", pcfg)
    timings["train_s"] = time.time() - t1
    print("== 2/4 train the full variant per motion setting (K, Delta, rendering scale)")
    t1 = time.time()
    run_motion_sweep(work / "demos", work / "runs", pcfg, workers=workers)
    sweep_pol, sweep_data = load_sweep(work / "runs")
    timings["train_sweep_s"] = time.time() - t1
    pol = policy_dirs(work / "runs")
    print("== 3/4 experiments")
    t2 = time.time()
    ev = work / "eval"
    ms = cfg.max_seconds
    abl_rows, abl = ablation(pol, list(cfg.tasks), cfg.ablation_trials, ev, workers, ms)
    rgb = rgb_control(
        policy_dirs(work / "runs", RGB_PAIR),
        list(cfg.tasks),
        cfg.ablation_trials,
        ev,
        workers,
        ms,
    )
    _, exe = execution(
        pol["full"], list(cfg.tasks), cfg.execution_trials, ev, workers=workers, max_seconds=ms
    )
    lat = latency_study(
        {"static": pol["static"], "full": pol["full"]},
        list(cfg.latency_tasks),
        cfg.latency_trials,
        cfg.latencies,
        ev,
        workers,
        ms,
    )
    vis = visual_shifts(
        {"static": pol["static"], "full": pol["full"]},
        list(LEVEL1),
        cfg.visual_trials,
        ev,
        workers,
        ms,
    )
    sweep = history_sweep(
        sweep_pol,
        sweep_data,
        list(cfg.sweep_tasks),
        cfg.sweep_trials,
        ev,
        workers,
        ms,
    )
    ql = query_latency(pol["full"], cfg.query_latency_queries)
    timings["experiments_s"] = time.time() - t2
    rec_path = work / "runs" / "distill" / "reconstruction.json"
    recon = json.loads(rec_path.read_text()) if rec_path.exists() else None
    summary = {
        "ablation": {v: _strip(b) for v, b in abl.items()},
        "ablation_levels": {
            v: {lv: _strip(x) for lv, x in b["levels"].items()} for v, b in abl.items()
        },
        "ablation_tasks": {
            v: {t: _strip(x) for t, x in b["tasks"].items()} for v, b in abl.items()
        },
        "execution": {
            e: {
                **_strip(b),
                **{
                    k: b[k]
                    for k in b
                    if k.endswith("_ms")
                    or k in ("idle_ticks", "boundary_jerk", "jerk", "switch_gap", "guided_cost")
                },
            }
            for e, b in exe.items()
        },
        "latency_study": lat,
        "visual_shifts": vis,
        "rgb_control": rgb,
        "history_sweep": sweep,
        "failures": {v: b["failures"] for v, b in abl.items()},
        "reconstruction": recon,
        "query_latency": ql,
        "meta": {
            "quick": quick,
            "config": asdict(cfg),
            "execution_latency_s": PAPER_LATENCY,
            "paper_ablation_sr": PAPER_ABLATION,
            "date": time.strftime("%Y-%m-%d"),
            "timings_s": timings,
            "units": "sr and sr_ci95 in percent; ms = manipulation score (0-100)",
        },
    }
    atomic_write_json(results / "summary.json", summary)
    from dwamlib.deploy.ablation import markdown_table as exe_table

    paper = _paper_column(VARIANTS)
    atomic_write_text(results / "ablation.md", markdown_table(abl, "variant", paper) + "\n")
    atomic_write_text(results / "execution.md", exe_table(exe) + "\n")
    atomic_write_text(results / "visual_shifts.md", visual_table(vis) + "\n")
    atomic_write_text(results / "rgb_control.md", markdown_table(rgb, "policy") + "\n")
    atomic_write_text(results / "sweep.md", sweep_table(sweep) + "\n")
    sweep_figure(sweep, results / "sweep.png")
    ablation_figure(abl, results / "ablation.png")
    latency_figure(lat, results / "latency.png")
    from dwamlib.eval.artefacts import ship

    cmd = "python -m dwamlib reproduce" + (" --quick" if quick else "")
    ship_to = work / "data" if quick else Path("data")
    summary["meta"]["artefacts"] = str(ship_to)
    summary["meta"]["artefacts_bytes"] = ship(work / "runs", ship_to, cmd)["total_bytes"]
    timings["total_s"] = time.time() - t0
    summary["meta"]["timings_s"] = timings
    atomic_write_json(results / "summary.json", summary)
    print(f"== 4/4 results in {results} ({timings['total_s'] / 60:.1f} min)")
    print(markdown_table(abl, "variant", paper))
    print(exe_table(exe))
    return summary


def run_experiment(args) -> dict:
    """``python -m dwamlib experiment ablation|execution|latency|visual --runs R --out O``
    (``visual`` defaults to the level-1 tasks)."""
    from dwamlib.deploy.ablation import markdown_table as exe_table
    from dwamlib.train.pipeline import policy_dirs

    runs, out = Path(args.runs), Path(args.out)
    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    pol = policy_dirs(runs)
    ms = args.max_seconds
    if args.name == "ablation":
        avail = {v: p for v, p in pol.items() if (p / "weights.safetensors").exists()}
        if not avail:
            raise FileNotFoundError(f"no trained policies under {runs} (<variant>_s3/policy)")
        _, res = ablation(avail, tasks, args.trials, out, args.workers, ms)
        paper = _paper_column(avail)
        table = markdown_table(res, "variant", paper)
        ablation_figure(res, out / "ablation.png")
    elif args.name == "execution":
        lat = PAPER_LATENCY if args.latency is None else args.latency
        _, res = execution(pol["full"], tasks, args.trials, out, lat, args.workers, ms)
        table = exe_table(res)
    elif args.name == "rgb":
        res = rgb_control(
            policy_dirs(runs, RGB_PAIR),
            tasks,
            args.trials,
            out,
            args.workers,
            ms,
        )
        table = markdown_table(res, "policy")
    elif args.name == "sweep":
        from dwamlib.train.pipeline import load_sweep

        pols, roots = load_sweep(runs)
        res = history_sweep(pols, roots, tasks, args.trials, out, args.workers, ms)
        table = sweep_table(res)
        sweep_figure(res, out / "sweep.png")
    elif args.name == "visual":
        res = visual_shifts(
            {"static": pol["static"], "full": pol["full"]},
            tasks if args.tasks != "all" else list(LEVEL1),
            args.trials,
            out,
            args.workers,
            ms,
        )
        table = visual_table(res)
    else:
        res = latency_study(
            {"static": pol["static"], "full": pol["full"]},
            tasks,
            args.trials,
            (0.0, 0.1, 0.2, 0.4),
            out,
            args.workers,
            ms,
        )
        latency_figure(res, out / "latency.png")
        table = json.dumps(res, indent=1)
    atomic_write_json(out / f"{args.name}.json", res)
    atomic_write_text(out / f"{args.name}.md", table + "\n")
    print(table)
    return res
