"""The 12 moving-target tasks of the paper's real-world suite, re-created (the paper's appendix
"Real-World Task Suite").

Every task is "intercept and grasp a moving target": a physical target rests on a physical
carrier whose motion is randomised per seed. Seeds come in direction-ambiguous pairs: seeds 2k and
2k + 1 share every parameter except the sign of the motion, so their first frames are identical
while the target moves in opposite directions (the paper's motivating case: a single frame cannot
tell which way a belt runs or a turntable spins).

Self-propelled targets (the toy car, the toy rat) ride on a thin drive sled that stands for their
wheels or legs; the ball on the inclined rail rides in a cradle whose along-rail acceleration
models the incline (the rail is drawn level, so the two directions look the same).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dwamlib.choices import TASK_TITLES, check_names
from dwamlib.sim.trajectories import (
    Arc,
    Linear,
    Polynomial,
    Static,
    Trajectory,
    domino_trajectory,
)


@dataclass(frozen=True)
class TaskParams:
    """Everything random about one episode, drawn from the seed."""

    trajectory: Trajectory
    target_offset: tuple[float, float]  # target position on the carrier (carrier frame), m
    target_yaw: float  # target yaw relative to the carrier, rad
    sign: int  # +1 or -1: the direction bit that the ambiguous pair flips
    description: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    title: str
    level: int
    target: str
    carrier: str
    instructions: tuple[str, ...]  # training paraphrases
    held_out_instructions: tuple[str, ...]  # never used in training
    sample: Callable[[np.random.Generator, int], TaskParams]
    props: Callable[[TaskParams], list[dict]] = lambda p: []


# ---------------------------------------------------------------------------------------------
# samplers; each takes the pair's generator and the sign
# ---------------------------------------------------------------------------------------------


def _start(rng) -> np.ndarray:
    return np.array([rng.uniform(0.44, 0.6), rng.uniform(-0.12, 0.12)])


def _line(rng, sign, speed=(0.03, 0.07), accel=0.0, max_speed=math.inf) -> TaskParams:
    p0 = _start(rng)
    heading = rng.uniform(0, math.pi)
    v = rng.uniform(*speed)
    a = rng.uniform(*accel) if isinstance(accel, tuple) else accel
    u = sign * np.array([math.cos(heading), math.sin(heading), 0.0])
    traj = Linear((p0[0], p0[1], 0.0), tuple(u), v, a, max_speed, yaw=heading)
    return TaskParams(
        traj,
        (0.0, 0.0),
        0.0,
        sign,
        dict(start=p0.tolist(), heading=heading, speed=v, acceleration=a),
    )


def _line_rat(rng, sign) -> TaskParams:
    """Roughly straight: a slow lateral drift (curvature) on top of a straight run."""
    p0 = _start(rng)
    heading = rng.uniform(0, math.pi)
    v = rng.uniform(0.03, 0.06)
    k = rng.uniform(-0.004, 0.004)  # m/s^2 lateral
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    cx = (k * n[0], sign * v * u[0], p0[0])
    cy = (k * n[1], sign * v * u[1], p0[1])
    traj = Polynomial(cx, cy, 0.0, yaw=None)
    return TaskParams(
        traj, (0.0, 0.0), 0.0, sign, dict(start=p0.tolist(), heading=heading, speed=v, lateral=k)
    )


def _turntable(rng, sign, base_speed: float = 0.0) -> TaskParams:
    c = np.array([rng.uniform(0.5, 0.56), rng.uniform(-0.08, 0.08)])
    w = sign * rng.uniform(0.25, 0.6)
    r = rng.uniform(0.07, 0.13)
    phi = rng.uniform(0, 2 * math.pi)
    yaw = rng.uniform(0, math.pi)
    if base_speed:
        heading = rng.uniform(0, math.pi)
        v = rng.uniform(0.015, base_speed)
        u = sign * np.array([math.cos(heading), math.sin(heading), 0.0])
        traj = Linear((c[0], c[1], 0.0), tuple(u), v, yaw=heading, spin_rate=w)
    else:
        traj = Static((c[0], c[1], 0.0), 0.0, spin_rate=w)
    offset = (r * math.cos(phi), r * math.sin(phi))
    return TaskParams(traj, offset, yaw, sign, dict(centre=c.tolist(), omega=w, radius=r))


def _arc(rng, sign) -> TaskParams:
    p0 = _start(rng)
    radius = rng.uniform(0.18, 0.35)
    side = rng.choice([-1.0, 1.0])
    heading = rng.uniform(0, math.pi)
    u = np.array([math.cos(heading), math.sin(heading)])
    n = side * np.array([-u[1], u[0]])
    centre = p0 + radius * n
    angle0 = math.atan2(p0[1] - centre[1], p0[0] - centre[0])
    v = rng.uniform(0.03, 0.06)
    return TaskParams(
        Arc((centre[0], centre[1]), radius, angle0, sign * v, 0.0),
        (0.0, 0.0),
        0.0,
        sign,
        dict(start=p0.tolist(), radius=radius, speed=v),
    )


def _curve(rng, sign) -> TaskParams:
    """A smooth curved path: a cubic through the start point, traversed either way."""
    p0 = _start(rng)
    heading = rng.uniform(0, math.pi)
    v = rng.uniform(0.03, 0.06)
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    b2, b3 = rng.uniform(-0.006, 0.006), rng.uniform(-0.0008, 0.0008)
    # p(t) = p0 + s v t u + (b2 t^2 + s b3 t^3) n; s = sign reverses the direction of travel
    cx = (sign * b3 * n[0], b2 * n[0], sign * v * u[0], p0[0])
    cy = (sign * b3 * n[1], b2 * n[1], sign * v * u[1], p0[1])
    return TaskParams(
        Polynomial(cx, cy, 0.0),
        (0.0, 0.0),
        0.0,
        sign,
        dict(start=p0.tolist(), heading=heading, speed=v),
    )


def _on_carrier_yaw(params: TaskParams, rng, symmetric: bool) -> TaskParams:
    """Give a box target a random yaw on its carrier (cubes and snacks)."""
    yaw = rng.uniform(-math.pi / 4, math.pi / 4) if symmetric else 0.0
    return TaskParams(params.trajectory, params.target_offset, yaw, params.sign, params.description)


def _rail_props(p: TaskParams) -> list[dict]:
    d = p.description
    if "heading" not in d:
        return []
    h = d["heading"]
    x, y = d["start"]
    # one rail through the start point along the heading (drawn level: see the module docstring)
    rail = dict(
        type=6,
        size=[0.5, 0.008, 0.002],
        pos=[x, y, 0.001],
        euler=[0, 0, h],
        rgba=[0.6, 0.6, 0.62, 1],
    )
    return [rail]


def _belt_props(p: TaskParams) -> list[dict]:
    d = p.description
    h = d["heading"]
    x, y = d["start"]
    off = 0.064
    nx, ny = -math.sin(h) * off, math.cos(h) * off
    return [
        dict(
            type=6,
            size=[0.55, 0.006, 0.004],
            pos=[x + s * nx, y + s * ny, 0.004],
            euler=[0, 0, h],
            rgba=[0.5, 0.5, 0.52, 1],
        )
        for s in (-1, 1)
    ]


def _task(name, title, level, target, carrier, instr, held, sample, props=None):
    return TaskSpec(
        name,
        title,
        level,
        target,
        carrier,
        tuple(instr),
        tuple(held),
        sample,
        props or (lambda p: []),
    )


TASK_LIST: tuple[TaskSpec, ...] = (
    # level 1: linear motion
    _task(
        "line_car",
        "Line Car",
        1,
        "car",
        "sled",
        [
            "grasp the moving toy car",
            "pick up the car as it drives by",
            "catch the remote-controlled car",
            "grab the driving toy car and lift it",
        ],
        ["intercept the little car and pick it up", "lift the toy vehicle while it moves"],
        lambda rng, s: _line(rng, s, (0.03, 0.07)),
    ),
    _task(
        "line_tennis",
        "Line Tennis",
        1,
        "ball",
        "cradle",
        [
            "grasp the tennis ball rolling down the rail",
            "pick up the rolling ball",
            "catch the ball on the rail",
            "grab the tennis ball as it rolls",
        ],
        ["intercept the ball rolling along the rail", "lift the moving tennis ball"],
        lambda rng, s: _line(rng, s, (0.02, 0.04), accel=(0.005, 0.015), max_speed=0.08),
        _rail_props,
    ),
    _task(
        "line_cube",
        "Line Cube",
        1,
        "cube",
        "belt",
        [
            "pick up the cube on the conveyor belt",
            "grasp the moving cube",
            "grab the block riding the belt",
            "lift the cube off the conveyor",
        ],
        ["intercept the cube on the belt", "take the red block from the moving belt"],
        lambda rng, s: _on_carrier_yaw(_line(rng, s, (0.03, 0.07)), rng, True),
        _belt_props,
    ),
    _task(
        "line_rat",
        "Line Rat",
        1,
        "rat",
        "sled",
        [
            "grasp the moving toy rat",
            "pick up the scurrying rat",
            "catch the self-propelled toy",
            "grab the toy rat as it runs",
        ],
        ["intercept the running toy mouse", "lift the moving toy rat"],
        _line_rat,
    ),
    # level 2: uniform circular motion on a turntable
    _task(
        "tt_ball",
        "TT-Ball",
        2,
        "ball",
        "turntable",
        [
            "grasp the ball on the turntable",
            "pick up the spinning ball",
            "catch the ball riding the turntable",
            "grab the ball as the table turns",
        ],
        ["intercept the ball on the rotating plate", "lift the ball off the turntable"],
        lambda rng, s: _turntable(rng, s),
    ),
    _task(
        "tt_cube",
        "TT-Cube",
        2,
        "cube",
        "turntable",
        [
            "pick up the cube on the turntable",
            "grasp the rotating cube",
            "grab the block on the spinning table",
            "lift the cube off the turntable",
        ],
        ["intercept the cube going round", "take the block from the rotating plate"],
        lambda rng, s: _turntable(rng, s),
    ),
    _task(
        "tt_snack",
        "TT-Snack",
        2,
        "snack",
        "turntable",
        [
            "pick up the snack on the turntable",
            "grasp the spinning snack bar",
            "grab the snack as it goes round",
            "lift the snack off the turntable",
        ],
        ["intercept the snack on the rotating plate", "take the snack from the turntable"],
        lambda rng, s: _turntable(rng, s),
    ),
    _task(
        "tt_rat",
        "TT-Rat",
        2,
        "rat",
        "turntable",
        [
            "grasp the toy rat on the turntable",
            "pick up the rat going round",
            "catch the toy rat on the spinning table",
            "grab the rotating toy rat",
        ],
        ["intercept the toy mouse on the turntable", "lift the rat off the rotating plate"],
        lambda rng, s: _turntable(rng, s),
    ),
    # level 3: compound motion
    _task(
        "complex_rat",
        "Complex Rat",
        3,
        "rat",
        "sled",
        [
            "grasp the toy rat on its curved path",
            "pick up the rat as it turns",
            "catch the toy rat running a curve",
            "grab the curving toy rat",
        ],
        ["intercept the toy mouse on its bend", "lift the rat while it turns"],
        _arc,
    ),
    _task(
        "complex_cube_a",
        "Complex Cube A",
        3,
        "cube",
        "turntable",
        [
            "pick up the cube on the moving turntable",
            "grasp the cube on the conveyor turntable",
            "grab the block spinning on the belt",
            "lift the cube off the travelling turntable",
        ],
        [
            "intercept the cube on the turntable riding the belt",
            "take the block from the moving, spinning plate",
        ],
        lambda rng, s: _turntable(rng, s, base_speed=0.035),
    ),
    _task(
        "complex_cube_b",
        "Complex Cube B",
        3,
        "cube",
        "vehicle",
        [
            "pick up the cube on the curving vehicle",
            "grasp the cube riding the car",
            "grab the block from the turning vehicle",
            "lift the cube off the moving car",
        ],
        ["intercept the cube on the vehicle's curved path", "take the block from the car"],
        lambda rng, s: _on_carrier_yaw(_curve(rng, s), rng, True),
    ),
    _task(
        "complex_tennis",
        "Complex Tennis",
        3,
        "ball",
        "tray",
        [
            "grasp the ball in the moving tray",
            "pick up the tennis ball on its curved path",
            "catch the ball riding the tray",
            "grab the tennis ball as the tray turns",
        ],
        ["intercept the ball in the curving tray", "lift the tennis ball out of the tray"],
        _curve,
    ),
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in TASK_LIST}
check_names("sim.tasks.TASKS", ((t.name, t.title) for t in TASK_LIST), TASK_TITLES)


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; the tasks are {', '.join(TASKS)}")
    return TASKS[name]


def task_of_instruction(instruction: str) -> str:
    """The task an instruction of the suite names (training or held-out paraphrase)."""
    for name, spec in TASKS.items():
        if instruction in spec.instructions or instruction in spec.held_out_instructions:
            return name
    raise ValueError(f"{instruction!r} is not an instruction of any task of dwamlib.sim.TASKS")


def sample_params(task: TaskSpec, seed: int, trajectory: str | None = None) -> TaskParams:
    """The episode parameters of ``seed``: seeds 2k and 2k + 1 differ only in the motion sign.

    ``trajectory="domino-1"|"domino-2"|"domino-3"`` replaces the carrier's path by a DOMINO-style
    trajectory from the same start (turntables keep their spin and ride it).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    index = list(TASKS).index(task.name)
    rng = np.random.default_rng([index, int(seed) // 2])
    sign = 1 if seed % 2 == 0 else -1
    params = task.sample(rng, sign)
    if trajectory is None or trajectory == "task":
        return params
    t = trajectory
    if not (isinstance(t, str) and t.startswith("domino-") and t[-1] in "123"):
        raise ValueError(f"trajectory must be None, 'task' or 'domino-1|2|3', got {t!r}")
    level = int(t[-1])
    start = params.trajectory.state(0.0)
    mrng = np.random.default_rng([index, int(seed), level, 7])
    traj = domino_trajectory(level, mrng, start=tuple(start.pos), z=float(start.pos[2]))
    if start.spin_rate:
        traj = _Spinning(traj, start.spin_rate)
    return TaskParams(
        traj,
        params.target_offset,
        params.target_yaw,
        sign,
        {**params.description, "motion": trajectory},
    )


@dataclass(frozen=True)
class _Spinning(Trajectory):
    """A trajectory whose platform also carries a disc spinning at a constant rate."""

    inner: Trajectory
    spin_rate: float

    def state(self, t: float):
        s = self.inner.state(t)
        return type(s)(s.pos, s.yaw, s.vel, s.yaw_rate, self.spin_rate * t, self.spin_rate)


__all__ = [
    "TASKS",
    "TASK_LIST",
    "TaskParams",
    "TaskSpec",
    "get_task",
    "sample_params",
    "task_of_instruction",
]
