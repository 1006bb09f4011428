"""Score any policy on the suite through gymnasium (``dwamlib.sim.gym_env``).

A policy here is anything with LeRobot's ``reset()`` / ``select_action(observation)`` (an
``observation.images.<camera>`` / ``observation.state`` / ``task`` dict, one action (1, 8) or
(8,) back): a LeRobot policy, or a dwamlib policy behind ``dwamlib.deploy.LeRobotInterface``.
The trials are the evaluator's (``dwamlib.rollout``): trial i of a task runs seed
``seed_offset + i`` (the test seeds ``EVAL_SEED_OFFSET`` by default), to the episode's own end
(30 s) unless ``max_seconds`` stops it sooner, and the rows summarise with
``rollout.summarise`` (Wilson intervals per task, level and overall).
"""

from __future__ import annotations

import inspect
import math

import numpy as np
from tqdm.auto import tqdm

import dwamlib  # noqa: F401  (registers the environments)
from dwamlib.choices import GYM_IDS
from dwamlib.fr3 import CONTROL_DT
from dwamlib.rollout import EVAL_SEED_OFFSET
from dwamlib.sim import TASKS
from dwamlib.sim.gym_env import lerobot_observation
from dwamlib.utils.checks import is_count


def run_gym_episode(agent, env, seed: int, max_seconds: float | None = None) -> dict:
    """One episode of ``agent`` in the gymnasium environment ``env`` of this suite. ``agent``
    is reset with the seed when its ``reset`` takes one (dwamlib's interface seeds its sampler
    with it, as the evaluator does), else plainly."""

    if "seed" in inspect.signature(agent.reset).parameters:
        agent.reset(seed=seed)
    else:
        agent.reset()
    obs, info = env.reset(seed=int(seed))
    steps, reward, commands = 0, 0.0, []
    limit = math.inf if max_seconds is None else max_seconds
    terminated = truncated = False
    while not (terminated or truncated) and steps * CONTROL_DT < limit - 1e-9:
        action = agent.select_action(lerobot_observation(obs, info))
        if hasattr(action, "detach"):  # a torch tensor
            action = action.detach().cpu().numpy()
        action = np.asarray(action, np.float64).reshape(-1)
        commands.append(action)
        obs, r, terminated, truncated, info = env.step(action)
        reward += r
        steps += 1
    return {
        "success": bool(info["is_success"]),
        "manipulation_score": float(info["manipulation_score"]),
        "failure_reason": info["failure_reason"],
        "steps": steps,
        "return": reward,
        "actions": np.asarray(commands),
    }


def score_suite(
    agent,
    name: str = "policy",
    tasks: list[str] | None = None,
    trials: int = 20,
    seed_offset: int = EVAL_SEED_OFFSET,
    max_seconds: float | None = None,
    progress: bool = True,
    **env_kwargs,
) -> list[dict]:
    """``trials`` episodes of ``agent`` per task (all twelve by default); one row per trial
    (name, task, level, seed, success, manipulation_score, failure_reason, steps), in the
    evaluator's row format. ``env_kwargs`` go to ``gymnasium.make`` (``obs_type``,
    ``cameras``, ``image_size``, ``clock``, ``visual_shift``, ...)."""
    import gymnasium

    tasks = list(GYM_IDS) if tasks is None else list(tasks)
    unknown = [t for t in tasks if t not in GYM_IDS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; the suite's tasks are {list(GYM_IDS)}")
    if not is_count(trials, 1):
        raise ValueError(f"trials must be an integer >= 1, got {trials!r}")
    rows = []
    bar = tqdm(total=len(tasks) * trials, desc=f"{name} on the suite", disable=not progress)
    for task in tasks:
        env = gymnasium.make(GYM_IDS[task], **env_kwargs)
        try:
            for i in range(trials):
                out = run_gym_episode(agent, env, seed_offset + i, max_seconds)
                out.pop("actions")
                rows.append(
                    dict(out, name=name, task=task, level=TASKS[task].level, seed=seed_offset + i)
                )
                bar.update()
        finally:
            env.close()
    bar.close()
    return rows
