"""The scripted expert: a privileged interception planner (the paper's Section 5.1 and appendix
"Real-World Task Suite").

It reads the true target state and the carrier's trajectory (privileged information no policy
gets), predicts where the target will be, chooses the earliest interception time at which the
gripper can be above that point, flies there, descends while tracking the target with a
feed-forward lead, closes, and lifts. Poses are turned into joint targets by damped least squares
on the grip site. It acts at 20 Hz through the same ``env.step`` as any policy, and retries when a
grasp misses.
"""

from __future__ import annotations

import math

import numpy as np

from dwamlib.motion import MotionHistory
from dwamlib.sim.env import CONTROL_DT, MovingTargetEnv, Observation, make_env
from dwamlib.sim.ik import DampedLeastSquaresIK, down_rotation

HOVER = 0.09  # m above the grasp point before descending
APPROACH_SPEED = 0.45  # m/s, straight-line flight to the hover point
DESCENT_SPEED = 0.22  # m/s
LEAD = 0.08  # s: the position servos lag the command by about this much
CLOSE_STEPS = 8  # control steps with the gripper closing before lifting
LIFT = 0.12  # m
FINGERTIP_CLEARANCE = 0.013  # m: keep the grip point this far above the carrier's top


class ScriptedExpert:
    """``ScriptedExpert(env)``: ``reset()`` per episode, then ``act(observation)`` per step."""

    def __init__(
        self,
        env: MovingTargetEnv,
        *,
        max_attempts: int = 3,
    ):
        self.env = env
        self.max_attempts = max_attempts
        self._ik: DampedLeastSquaresIK | None = None
        self._ik_model = None

    def reset(self) -> None:
        env = self.env
        if env.model is None:
            raise RuntimeError("reset the environment before the expert")
        if self._ik_model is not env.model:
            self._ik = DampedLeastSquaresIK(env.model, env._grip, env._qadr, env._dadr)
            self._ik_model = env.model
        self.phase = "approach"
        self.attempts = 0
        self._q = env.state()[:7].astype(float)
        self._p = env.ee_position()
        self._yaw = 0.0
        self._z_off = HOVER
        self._count = 0
        self._last = np.r_[self._q, 1.0]

    # --------------------------------------------------------------------------------------

    def _grasp_point(self, dt: float) -> tuple[np.ndarray, float]:
        env = self.env
        pos, yaw = env.predict_target(dt)
        floor = env._carrier_state(env.time + dt).pos[2] + env.carrier_top + FINGERTIP_CLEARANCE
        g = pos.copy()
        g[2] = max(pos[2], floor)
        return g, yaw

    def _grasp_yaw(self, target_yaw: float) -> float:
        """Gripper yaw that closes the fingers across the target, nearest the current one."""
        kind = self.env.task.target
        if kind == "ball":
            return self._yaw
        period = math.pi / 2 if kind == "cube" else math.pi
        best, best_d = self._yaw, math.inf
        for k in range(-6, 7):
            cand = target_yaw + k * period
            if -2.6 <= cand <= 2.1 and abs(cand - self._yaw) < best_d:
                best, best_d = cand, abs(cand - self._yaw)
        return best

    def _intercept_time(self) -> float:
        ee = self._p
        for tau in np.arange(0.2, 8.0, 0.1):
            g, _ = self._grasp_point(float(tau))
            hover = g + np.array([0, 0, HOVER])
            if not self.env.workspace.contains(g, margin=-0.02):
                continue
            if np.linalg.norm(hover - ee) / APPROACH_SPEED <= tau - 0.15:
                return float(tau)
        return 0.2

    def _command(self, pos: np.ndarray, yaw: float, gripper: float) -> np.ndarray:
        q = self._ik.solve(self._q, pos, down_rotation(yaw))
        self._q = q
        self._last = np.r_[q, gripper]
        return self._last

    def act(self, observation: Observation | None = None) -> np.ndarray:
        """The next (8,) action: 7 joint targets + gripper (1 = open)."""
        env = self.env
        step = APPROACH_SPEED * CONTROL_DT
        if self.phase == "approach":
            tau = self._intercept_time()
            g, tyaw = self._grasp_point(tau)
            goal = g + np.array([0, 0, HOVER])
            d = goal - self._p
            n = np.linalg.norm(d)
            self._p = goal if n <= step else self._p + d * (step / n)
            want = self._grasp_yaw(tyaw)
            self._yaw += float(np.clip(want - self._yaw, -0.15, 0.15))
            here, _ = self._grasp_point(LEAD)
            near = np.linalg.norm(self._p - (here + [0, 0, HOVER])) < 0.02
            if near and np.linalg.norm(env.ee_position() - self._p) < 0.03:
                self.phase, self._z_off = "descend", HOVER
            return self._command(self._p, self._yaw, 1.0)
        if self.phase == "descend":
            g, tyaw = self._grasp_point(LEAD)
            self._z_off = max(0.0, self._z_off - DESCENT_SPEED * CONTROL_DT)
            self._p = g + np.array([0, 0, self._z_off])
            self._yaw += float(np.clip(self._grasp_yaw(tyaw) - self._yaw, -0.15, 0.15))
            if self._z_off == 0.0:
                now, _ = self._grasp_point(0.0)
                if np.linalg.norm(env.ee_position() - now) < 0.012:
                    self.phase, self._count = "close", 0
            return self._command(self._p, self._yaw, 1.0)
        if self.phase == "close":
            g, tyaw = self._grasp_point(LEAD)
            self._p = g
            self._count += 1
            if self._count >= CLOSE_STEPS:
                self.phase, self._count = "lift", 0
                self._lift_from = self._p.copy()
            return self._command(self._p, self._yaw, 0.0)
        if self.phase == "lift":
            self._count += 1
            z = min(LIFT, self._count * 0.15 * CONTROL_DT)
            self._p = self._lift_from + np.array([0, 0, z])
            if self._count > 6 and not env.grasped() and self.attempts + 1 < self.max_attempts:
                self.attempts += 1
                self.phase = "retreat"
                self._count = 0
            return self._command(self._p, self._yaw, 0.0)
        if self.phase == "retreat":  # open and climb back up, then approach again
            self._count += 1
            self._p = self._p + np.array([0, 0, 0.15 * CONTROL_DT])
            if self._count >= 6:
                self.phase = "approach"
            return self._command(self._p, self._yaw, 1.0)
        raise AssertionError(self.phase)


def expert_history(
    task: str,
    seed: int,
    steps: int,
    history=None,
    *,
    camera: str = "head",
    **env_kw,
) -> tuple[Observation, object]:
    """The scripted expert run for ``steps`` control steps on (task, seed), every ``camera``
    frame pushed into ``history`` (a ``dwamlib.motion.MotionHistory``; default a fresh one):
    the state a policy would query from mid-episode. Returns (the last observation, the
    history), the last frame pushed too. ``env_kw`` go to ``make_env``."""

    history = history if history is not None else MotionHistory()
    env = make_env(task, seed=seed, cameras=(camera,), **env_kw)
    try:
        obs = env.reset()
        expert = ScriptedExpert(env)
        expert.reset()
        for _ in range(steps):
            history.push(obs.images[camera], obs.time)
            obs, info = env.step(expert.act(obs))
            if info.done:
                break
        history.push(obs.images[camera], obs.time)
    finally:
        env.close()
    return obs, history
