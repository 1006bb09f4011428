"""The robot seen by the real-time runtime, and the safety layer between a policy and the arm.

``Robot`` is what a user implements for their own arm: ``read_state`` (8,) = 7 joint positions
(rad) + gripper opening in [0, 1], ``read_images`` (camera -> (H, W, 3) uint8), ``command(q,
gripper)`` for one control period, ``hold()`` to keep the last command for one period, ``now()``
in seconds, and ``done`` when the episode is over. The simulator's implementation is
``dwamlib.sim.MujocoRobot``; nothing here needs MuJoCo.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from dwamlib.fr3 import (
    CONTROL_DT,
    DDDQ_MAX,
    DDQ_MAX,
    DQ_MAX,
    Q_MAX,
    Q_MIN,
    clip_command,
    limit_command,
)


class Robot(ABC):
    @abstractmethod
    def read_state(self) -> np.ndarray: ...

    @abstractmethod
    def read_images(self) -> dict[str, np.ndarray]: ...

    @abstractmethod
    def command(self, q: np.ndarray, gripper: float) -> None: ...

    def hold(self) -> None:
        """Keep the last command for one control period (the default sends nothing)."""
        return None

    def now(self) -> float:
        return time.monotonic()

    @property
    def done(self) -> bool:
        return False

    def end_thread(self) -> None:
        """Called by the runtime's control thread before it ends (release what it opened)."""
        return None

    def close(self) -> None:
        """Release the hardware (the caller's job once the runtime has returned)."""
        return None


@dataclass
class SafetyLayer:
    """Joint position and velocity limits on every command; bad input makes the robot hold.

    Defaults: the FR3's FCI limits (``dwamlib.fr3``), applied by ``clip_command`` as in the
    simulator. ``check_state`` says whether a robot
    reading can be trusted (8 finite values, joints inside the limits up to ``state_tolerance``
    rad, gripper in [0, 1]); ``filter`` returns the command that may be sent, or None when the
    action or the last command is non-finite, misshapen or out of range (the runtime then holds
    position). The command it returns always lies inside the position limits and within one
    period's velocity limit of the last command.

    With ``limit_acceleration`` (on in ``RealCore``, the runtime of a real arm) the command also
    keeps the joint acceleration and jerk within the FR3's limits (``dwamlib.fr3.limit_command``:
    libfranka's ``kMaxJointAcceleration`` / ``kMaxJointJerk``), from the velocity and
    acceleration of the commands it returned before; ``hold()`` tells it the robot held (its
    command velocity is zero again). ``limited`` counts the joints whose command it changed
    beyond the position and velocity limits.
    """

    q_min: np.ndarray = field(default_factory=lambda: Q_MIN.copy())
    q_max: np.ndarray = field(default_factory=lambda: Q_MAX.copy())
    dq_max: np.ndarray = field(default_factory=lambda: DQ_MAX.copy())
    dt: float = CONTROL_DT
    state_tolerance: float = 0.05  # rad beyond a limit that a reading may show (sensor noise)
    limit_acceleration: bool = False
    ddq_max: np.ndarray = field(default_factory=lambda: DDQ_MAX.copy())
    dddq_max: np.ndarray = field(default_factory=lambda: DDDQ_MAX.copy())
    limited: int = 0  # joints whose command the acceleration and jerk limits changed
    # the velocity and acceleration of the last command returned (None: from rest)
    _v: np.ndarray | None = field(default=None, init=False, repr=False)
    _a: np.ndarray | None = field(default=None, init=False, repr=False)
    clipped_position: int = 0
    clipped_velocity: int = 0
    refused: int = 0  # actions refused (non-finite)
    refused_state: int = 0  # readings or last commands refused (non-finite, out of range)

    def _joints_ok(self, q: np.ndarray) -> bool:
        """7 finite joint positions within the limits, up to ``state_tolerance``."""
        tol = self.state_tolerance
        return (
            q.shape == (7,)
            and bool(np.isfinite(q).all())
            and bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))
        )

    def check_state(self, state) -> bool:
        """True when a ``read_state()`` (8,) can be used; counts the refusals."""
        s = np.asarray(state, dtype=np.float64)
        tol = self.state_tolerance
        ok = s.shape == (8,) and self._joints_ok(s[:7]) and bool(-tol <= s[7] <= 1 + tol)
        if not ok:
            self.refused_state += 1
        return ok

    def filter(self, action: np.ndarray, last_q: np.ndarray) -> tuple[np.ndarray, float] | None:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (8,):
            raise ValueError(f"an action must be (8,) = 7 joints + gripper, got {a.shape}")
        if not np.isfinite(a).all():
            self.refused += 1
            return None
        last = np.asarray(last_q, dtype=np.float64)
        if not self._joints_ok(last):
            self.refused_state += 1
            return None
        q, clipped_position, clipped_velocity = clip_command(
            a[:7], last, q_min=self.q_min, q_max=self.q_max, dq_max=self.dq_max, dt=self.dt
        )
        self.clipped_position += clipped_position
        self.clipped_velocity += clipped_velocity
        if self.limit_acceleration:
            rest = self._v is None
            v0, a0 = (np.zeros(7), np.zeros(7)) if rest else (self._v, self._a)
            smooth, v, acc = limit_command(
                a[:7], last, v0, a0, q_min=self.q_min, q_max=self.q_max, dq_max=self.dq_max,
                ddq_max=self.ddq_max, dddq_max=self.dddq_max, dt=self.dt,
            )  # fmt: skip
            self.limited += int(np.sum(np.abs(smooth - q) > 1e-12))
            self._v, self._a, q = v, acc, smooth
        return q, float(np.clip(a[7], 0.0, 1.0))

    def hold(self) -> None:
        """The robot held its position this period: the commands start again from rest."""
        self._v = self._a = None
