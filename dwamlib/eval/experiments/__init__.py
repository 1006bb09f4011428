"""The experiments that mirror the paper's tables: a registry that ``reproduce``, the
``experiment`` command and notebook 09 loop over.

Each experiment is a module with
    inputs(runs) -> dict        the keyword arguments of ``run`` found in a pipeline run folder
                                (``{"policies": {name: policy folder}, ...}``)
    run(protocol, **inputs)     resumable trials under a ``Protocol`` -> a JSON-ready result
    table(result) -> str        its markdown table (``dwamlib.eval.tables``)
    summary(result) -> dict     its blocks of ``results/summary.json``
    figure(result)              a matplotlib ``Figure`` (optional)

    ablation    the two motion paths: static, flow_only, kinematic_only, full, synchronous protocol
    references  oracle_state, oracle_state_no_velocity, oracle_token, bc_image on the same protocol
    execution   synchronous vs RealCore vs RTC under the realtime clock at the paper's latency
    latency     success against injected latency, static and full, synchronous and RTC
    visual      in-distribution vs background, object colour and lighting shifts
    sweep       the full variant per motion setting (K, Delta, rendering scale)
    rgb         the RGB-history control against flow_only

``DIAGNOSTICS`` are experiments of the same form on the full policy that ``reproduce`` leaves
out (the ``experiment`` command runs them; notebook 11 reads their results):

    estimate    the target estimate's closed-loop error, and success with the truth instead
    open_loop   the open-loop joint error on training and validation windows
    grasp       when and how far from the target the gripper first shuts, beside the expert

Adding an experiment is adding a module and a line to ``EXPERIMENTS`` (or ``DIAGNOSTICS``).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

from dwamlib.choices import EXPERIMENT_NAMES, check_names
from dwamlib.eval.experiments import (
    ablation,
    estimate,
    execution,
    grasp,
    latency,
    open_loop,
    references,
    rgb,
    sweep,
    visual,
)
from dwamlib.model.config import VARIANTS


@dataclass(frozen=True)
class Experiment:
    """An experiment of the registry. ``file``: the stem of its table and figure in
    ``results/``; ``trials`` and ``tasks``: the fields of ``ReproduceConfig`` that set its
    protocol in ``reproduce``."""

    name: str
    module: ModuleType
    title: str
    file: str
    trials: str = "ablation_trials"
    tasks: str = "tasks"

    def inputs(self, runs) -> dict:
        return self.module.inputs(runs)

    def run(self, protocol, **inputs) -> dict:
        return self.module.run(protocol, **inputs)

    def table(self, result: dict) -> str:
        return self.module.table(result)

    def summary(self, result: dict) -> dict:
        return self.module.summary(result)

    def figure(self, result: dict):
        """A matplotlib ``Figure``, or None where the experiment has none."""
        fn = getattr(self.module, "figure", None)
        return None if fn is None else fn(result)


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("ablation", ablation, "the two motion paths (synchronous protocol)", "ablation"),
        Experiment(
            "references", references, "reference policies, the ablation's protocol", "references"
        ),
        Experiment("rgb", rgb, "RGB-history control", "rgb_control"),
        Experiment(
            "execution",
            execution,
            "execution ablation (realtime clock)",
            "execution",
            "execution_trials",
        ),
        Experiment(
            "latency",
            latency,
            "success against injected latency",
            "latency",
            "latency_trials",
            "latency_tasks",
        ),
        Experiment(
            "visual", visual, "visual shifts", "visual_shifts", "visual_trials", "level1_tasks"
        ),
        Experiment("sweep", sweep, "motion-setting sweep", "sweep", "sweep_trials", "sweep_tasks"),
    )
}
DIAGNOSTICS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("estimate", estimate, "the target estimate and the truth instead", "estimate"),
        Experiment("open_loop", open_loop, "open-loop error on demonstration windows", "open_loop"),
        Experiment("grasp", grasp, "the first closing of the gripper", "grasp"),
    )
}
# the CLI's choices
check_names("eval.experiments.EXPERIMENTS", {**EXPERIMENTS, **DIAGNOSTICS}, EXPERIMENT_NAMES)


def get_experiment(name: str) -> Experiment:
    every = {**EXPERIMENTS, **DIAGNOSTICS}
    if name not in every:
        raise KeyError(f"unknown experiment {name!r}; experiments: {list(every)}")
    return every[name]


__all__ = ["DIAGNOSTICS", "EXPERIMENTS", "VARIANTS", "Experiment", "get_experiment"]
