"""The names the command line offers, importable without what they name.

``python -m dwamlib --help`` (and ``deploy`` on a machine with a real arm) must not import MuJoCo
or the evaluation to build its parser, so the choices live here as plain tuples; the modules that
own them check at import that they agree (``check_names``), so a shift or an experiment added in
one place and forgotten here fails loudly instead of going missing from the CLI.
"""

from __future__ import annotations

from collections.abc import Iterable

SHIFT_NAMES = ("background", "object_color", "lighting")  # sim.scene.VISUAL_SHIFTS but None
RANDOMISED = "randomised"  # a visual_shift: a new style per episode, drawn from its seed
SCENE_CHOICES = (*SHIFT_NAMES, RANDOMISED)  # every visual_shift but None (the clean scene)
# eval.experiments.EXPERIMENTS then DIAGNOSTICS, in the registry's order
EXPERIMENT_NAMES = (
    "ablation",
    "references",
    "rgb",
    "execution",
    "latency",
    "visual",
    "sweep",
    "estimate",
    "open_loop",
    "grasp",
)


# sim.tasks.TASKS, in order, with their gymnasium ids (``dwamlib.sim.gym_env``): the title's
# letters, as gymnasium's own ids are spelt ("TT-Cube" -> "dwamlib/TTCube-v0")
TASK_TITLES = (
    ("line_car", "Line Car"),
    ("line_tennis", "Line Tennis"),
    ("line_cube", "Line Cube"),
    ("line_rat", "Line Rat"),
    ("tt_ball", "TT-Ball"),
    ("tt_cube", "TT-Cube"),
    ("tt_snack", "TT-Snack"),
    ("tt_rat", "TT-Rat"),
    ("complex_rat", "Complex Rat"),
    ("complex_cube_a", "Complex Cube A"),
    ("complex_cube_b", "Complex Cube B"),
    ("complex_tennis", "Complex Tennis"),
)
TASK_NAMES = tuple(name for name, _ in TASK_TITLES)
GYM_IDS = {
    name: "dwamlib/" + "".join(ch for ch in title if ch.isalnum()) + "-v0"
    for name, title in TASK_TITLES
}
GYM_EPISODE_STEPS = 600  # sim.env.EPISODE_SECONDS (30 s) at 20 Hz


# the training recipes (dwamlib.recipe.RECIPES)
RECIPE_NAMES = ("competent",)


def check_names(what: str, names: Iterable, expected: tuple[str, ...]) -> None:
    """Raise if ``names`` (the owner's, in order) are not ``expected`` (this module's)."""
    names = tuple(names)
    if names != expected:
        raise RuntimeError(
            f"{what} names {list(names)} but dwamlib.choices lists {list(expected)}: "
            "update dwamlib/choices.py with the owner"
        )


__all__ = [
    "EXPERIMENT_NAMES",
    "RECIPE_NAMES",
    "RANDOMISED",
    "SCENE_CHOICES",
    "SHIFT_NAMES",
    "check_names",
]
