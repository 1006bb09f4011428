"""Damped-least-squares inverse kinematics on a MuJoCo site (position and orientation).

``dq = J^T (J J^T + lambda^2 I)^-1 e`` with e the 6-D pose error of the site, plus a null-space
pull towards a rest posture. It works on a scratch ``MjData`` so the simulation is untouched.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from dwamlib.sim.robot import HOME_Q, Q_MAX, Q_MIN


def down_rotation(yaw: float) -> np.ndarray:
    """Rotation of a gripper pointing straight down, turned by ``yaw`` about world z: (3, 3).

    The grip site's y axis (the fingers' closing axis) is ``(sin yaw, -cos yaw, 0)``.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rx = np.diag([1.0, -1.0, -1.0])
    return rz @ rx


def rotation_error(current: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector taking ``current`` to ``desired`` (both (3, 3))."""
    return 0.5 * sum(np.cross(current[:, i], desired[:, i]) for i in range(3))


class DampedLeastSquaresIK:
    def __init__(
        self,
        model: mujoco.MjModel,
        site: int,
        qadr: np.ndarray,
        dadr: np.ndarray,
        damping: float = 0.05,
        rest: np.ndarray = HOME_Q,
        rest_gain: float = 0.1,
        rotation_weight: float = 0.5,
    ):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site, self.qadr, self.dadr = site, qadr, dadr
        self.damping, self.rest, self.rest_gain = damping, rest, rest_gain
        self.rotation_weight = rotation_weight
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) and rotation (3, 3) at joint positions q."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3)

    def solve(
        self, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray, iterations: int = 4
    ) -> np.ndarray:
        """Joint positions that bring the site to (pos, rot), starting from q0."""
        q = np.array(q0, float)
        w = self.rotation_weight
        for _ in range(iterations):
            p, r = self.forward(q)
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jp, self._jr, self.site)
            jac = np.vstack([self._jp[:, self.dadr], w * self._jr[:, self.dadr]])
            err = np.concatenate([pos - p, w * rotation_error(r, rot)])
            jjt = jac @ jac.T + (self.damping**2) * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
            null = np.eye(len(q)) - pinv @ jac
            dq += null @ (self.rest_gain * (self.rest - q))
            q = np.clip(q + dq, Q_MIN + 1e-3, Q_MAX - 1e-3)
            if np.linalg.norm(err) < 1e-4:
                break
        return q
