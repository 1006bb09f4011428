"""dwamlib: a notebook-first workbench that reimplements DynamicWAM.

DynamicWAM is a world-action model for manipulating moving targets. Its motion representation has
two paths: a history of rendered optical-flow frames encoded with the current image by a frozen
video VAE (where motion is), and 12-D kinematic descriptors turned into tokens for the action
expert (how far and how fast). See ``README.md`` for the package map and the notebooks.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"


def quick_mode() -> bool:
    """True when ``DWAM_QUICK`` asks every notebook and end-to-end command to shrink for CI.

    Any value other than empty, ``0``, ``false`` or ``no`` switches quick mode on.
    """
    return os.environ.get("DWAM_QUICK", "").strip().lower() not in ("", "0", "false", "no")


def register_envs() -> None:
    """Register the twelve tasks as gymnasium environments under ``dwamlib/``
    (``dwamlib.choices.GYM_IDS``; ``gymnasium.make("dwamlib/TTCube-v0")``). Called on import; a
    second call changes nothing. Imports gymnasium, not MuJoCo: the environment is built on
    ``make``."""
    import gymnasium

    from dwamlib.choices import GYM_EPISODE_STEPS, GYM_IDS

    for task, env_id in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="dwamlib.sim.gym_env:MovingTargetGymEnv",
                kwargs={"task": task},
                max_episode_steps=GYM_EPISODE_STEPS,
            )


register_envs()

__all__ = ["__version__", "quick_mode", "register_envs"]
