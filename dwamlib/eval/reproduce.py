"""``python -m dwamlib reproduce`` and ``python -m dwamlib experiment NAME``.

``reproduce`` chains the competent recipe (``dwamlib.recipe``: demonstrations, every stage
and variant, then the motion sweep), the references and every experiment of the registry
(``dwamlib.eval.experiments.EXPERIMENTS``) under its ``Protocol`` from ``ReproduceConfig``, and
writes ``results/summary.json``, a markdown table and a figure per experiment, and the shipped
checkpoints. Every step resumes: rerun the command after an interruption.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from dwamlib.baselines import REFERENCES, train_reference
from dwamlib.eval.artefacts import ship
from dwamlib.eval.experiments import EXPERIMENTS, get_experiment, query_latency
from dwamlib.eval.experiments import ablation as _ablation
from dwamlib.eval.experiments.references import reference_dirs
from dwamlib.eval.experiments.visual import LEVEL1
from dwamlib.eval.protocol import LATENCIES, PAPER_LATENCY, Protocol
from dwamlib.recipe import get_recipe, reconstruction, run_recipe, run_sweep
from dwamlib.sim.tasks import TASKS
from dwamlib.utils.io import atomic_write_json, atomic_write_text


@dataclass
class ReproduceConfig:
    ablation_trials: int = 10  # per task and variant
    execution_trials: int = 5
    latency_trials: int = 3
    latencies: tuple[float, ...] = LATENCIES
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
            tasks=LEVEL1,  # the four level-1 tasks: every row, reference and demonstration
        )

    @property
    def level1_tasks(self) -> tuple[str, ...]:
        return LEVEL1

    def protocol(self, experiment: str, out: Path, workers: int | None = None) -> Protocol:
        """The trial settings of one experiment of the registry (its ``trials`` and ``tasks``
        fields of this config)."""
        exp = get_experiment(experiment)
        return Protocol(
            out,
            tasks=getattr(self, exp.tasks),
            trials=getattr(self, exp.trials),
            workers=workers,
            max_seconds=self.max_seconds,
            latency=PAPER_LATENCY,
            latencies=self.latencies,
        )


def train_references(data: Path, runs: Path, quick: bool = False) -> dict[str, Path]:
    """Every reference of ``dwamlib.baselines`` on ``data`` into ``runs/references/<name>``
    (skipped where its policy exists: resumable)."""

    out = reference_dirs(runs)
    for name in REFERENCES:
        if not (out[name] / "meta.json").exists():
            train_reference(name, data, out[name].parent, quick=quick)
    return out


def write_result(name: str, result: dict, folder: Path) -> str:
    """The experiment's table (.md) and figure (.png) in ``folder``; returns the table."""
    exp = get_experiment(name)
    table = exp.table(result)
    atomic_write_text(folder / f"{exp.file}.md", table + "\n")
    fig = exp.figure(result)
    if fig is not None:
        fig.savefig(folder / f"{exp.file}.png", dpi=120)
    return table


def reproduce(
    work: str | Path = "runs/reproduce",
    results: str | Path = "results",
    quick: bool = False,
    workers: int | None = None,
) -> dict:
    """Build the competent recipe's policies (``dwamlib.recipe``: every variant and the
    RGB control, then the motion sweep), the references on its demonstrations, run every
    experiment, write ``results`` and ship the checkpoints (``data/``; with ``quick`` under
    ``work/data`` so that a quick run never replaces them)."""

    cfg = ReproduceConfig.quick() if quick else ReproduceConfig()
    recipe = get_recipe("competent", quick=quick)
    if workers is not None:
        recipe = replace(recipe, workers=workers)
    work, results = Path(work), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    runs = work / "runs"
    t0 = time.time()
    timings = {}
    print(f"== 1/4 the {recipe.name} recipe -> {runs} (demonstrations, every stage and variant)")
    run_recipe(recipe, runs, recipe.variants + ("rgb_history",))
    timings["recipe_s"] = time.time() - t0
    print("== 2/4 the full variant per motion setting (K, Delta, rendering scale)")
    t1 = time.time()
    run_sweep(recipe, runs)
    timings["train_sweep_s"] = time.time() - t1
    print("== 2/4 train the reference policies")
    t1 = time.time()
    train_references(runs / "demos", runs, quick=quick)
    timings["train_references_s"] = time.time() - t1
    print("== 3/4 experiments")
    t2 = time.time()
    summary, tables = {}, {}
    for name, exp in EXPERIMENTS.items():
        protocol = cfg.protocol(name, work / "eval", workers)
        result = exp.run(protocol, **exp.inputs(runs))
        summary.update(exp.summary(result))
        tables[name] = write_result(name, result, results)
    full = _ablation.inputs(runs)["policies"]["full"]
    summary["query_latency"] = query_latency.measure(full, cfg.query_latency_queries)
    timings["experiments_s"] = time.time() - t2
    summary["reconstruction"] = reconstruction(recipe, runs)
    summary["meta"] = {
        "quick": quick,
        "recipe": recipe.name,
        "config": asdict(cfg),
        "execution_latency_s": PAPER_LATENCY,
        "paper_ablation_sr": _ablation.PAPER,
        "date": time.strftime("%Y-%m-%d"),
        "units": "sr and sr_ci95 in percent; ms = manipulation score (0-100)",
    }
    cmd = "python -m dwamlib reproduce" + (" --quick" if quick else "")
    ship_to = work / "data" if quick else Path("data")
    summary["meta"]["artefacts"] = str(ship_to)
    shipped = ship(runs, ship_to, cmd, summary=summary, recipe=recipe.to_dict())
    summary["meta"]["artefacts_bytes"] = shipped["total_bytes"]
    timings["total_s"] = time.time() - t0
    summary["meta"]["timings_s"] = timings
    atomic_write_json(results / "summary.json", summary)
    print(f"== 4/4 results in {results} ({timings['total_s'] / 60:.1f} min)")
    print(tables["ablation"])
    print(tables["execution"])
    return summary


def run_experiment(
    name: str,
    runs: str | Path,
    out: str | Path,
    *,
    trials: int = 10,
    tasks: tuple[str, ...] | None = None,
    workers: int | None = None,
    max_seconds: float | None = None,
    latency: float | None = None,
) -> dict:
    """``python -m dwamlib experiment NAME --runs R --out O``: one experiment of the registry on
    trained policies; writes ``O/NAME.json``, its table and figure. ``tasks`` None: every task
    (the level-1 tasks for ``visual``)."""
    exp = get_experiment(name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if tasks is None:
        tasks = LEVEL1 if name == "visual" else tuple(TASKS)
    protocol = Protocol(
        out,
        tasks=tasks,
        trials=trials,
        workers=workers,
        max_seconds=max_seconds,
        latency=PAPER_LATENCY if latency is None else latency,
    )
    result = exp.run(protocol, **exp.inputs(Path(runs)))
    atomic_write_json(out / f"{name}.json", result)
    table = exp.table(result)
    atomic_write_text(out / f"{name}.md", table + "\n")
    fig = exp.figure(result)
    if fig is not None:
        fig.savefig(out / f"{name}.png", dpi=120)
    print(table)
    return result
