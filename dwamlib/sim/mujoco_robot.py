"""``MujocoRobot``: a ``MovingTargetEnv`` behind the runtime's ``Robot`` interface.

It drives the environment under its realtime clock: a command runs one 50 ms control period of
physics, a hold lets the world move on with the arm still, so the world advances in step with the
wall-clock ticks of ``dwamlib.deploy.RealCore``.
"""

from __future__ import annotations

import numpy as np

from dwamlib.deploy.robot import Robot
from dwamlib.sim.env import CONTROL_DT, MovingTargetEnv, StepInfo


class MujocoRobot(Robot):
    """A ``MovingTargetEnv`` (realtime clock) behind the ``Robot`` interface."""

    def __init__(self, env: MovingTargetEnv, seed: int | None = None):
        if env.clock != "realtime":
            raise ValueError(
                "MujocoRobot needs an environment with clock='realtime' (the world must move "
                f"while the policy thinks), got clock={env.clock!r}"
            )
        self.env = env
        self.obs = env.reset(seed)
        self.last_info: StepInfo | None = None
        self.instruction = self.obs.instruction

    def read_state(self) -> np.ndarray:
        return self.env.state()

    def read_images(self) -> dict[str, np.ndarray]:
        return {c: self.env.render(c) for c in self.env.cameras}

    def command(self, q: np.ndarray, gripper: float) -> None:
        if self.env.done:
            return
        _, self.last_info = self.env.step(np.concatenate([np.asarray(q, float), [gripper]]))

    def hold(self) -> None:
        if not self.env.done:
            self.last_info = self.env.advance(CONTROL_DT) or self.last_info

    @property
    def done(self) -> bool:
        return self.env.done

    def outcome(self) -> dict:
        info = self.last_info
        if info is None:
            return {
                "success": False,
                "manipulation_score": 0.0,
                "failure_reason": None,
                "sim_time": float(self.env.time),
            }
        return {
            "success": bool(info.success),
            "manipulation_score": float(self.env.manipulation_score()),
            "failure_reason": info.failure_reason,
            "sim_time": float(self.env.time),
        }

    def end_thread(self) -> None:
        self.env.release_renderers()  # OpenGL contexts belong to the thread that made them

    def close(self) -> None:
        self.env.close()
