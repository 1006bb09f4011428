"""The MuJoCo FR3 moving-target simulator (the paper's Section 5.1 and appendix "Real-World Task
Suite").

``make_env(task, ...)`` builds one of the 12 tasks in ``TASKS``; ``ScriptedExpert`` is the
privileged interception planner that produces demonstrations.

Headless defaults, set before any OpenGL context exists: ``MUJOCO_GL=egl`` when no display is
set, and ``LP_NUM_THREADS=0`` so that Mesa's software rasteriser draws the small policy images in
the calling thread (about twice as fast as handing 64x64 frames to worker threads).
"""

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

from dwamlib.sim.env import (  # noqa: E402
    CONTROL_DT,
    CONTROL_HZ,
    EPISODE_SECONDS,
    FAILURE_REASONS,
    MovingTargetEnv,
    Observation,
    StepInfo,
    make_env,
)
from dwamlib.sim.mujoco_robot import MujocoRobot  # noqa: E402
from dwamlib.sim.tasks import TASK_LIST, TASKS, TaskSpec, get_task, sample_params  # noqa: E402

__all__ = [
    "CONTROL_DT",
    "CONTROL_HZ",
    "EPISODE_SECONDS",
    "FAILURE_REASONS",
    "TASKS",
    "TASK_LIST",
    "MovingTargetEnv",
    "MujocoRobot",
    "Observation",
    "StepInfo",
    "TaskSpec",
    "get_task",
    "make_env",
    "sample_params",
]
