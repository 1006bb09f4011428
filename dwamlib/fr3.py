"""The FR3 facts that the runtime and the simulator share, without MuJoCo (the paper's Section 5.1
and appendix "Real-World Task Suite").

The Franka FCI joint limits, the home pose, the 20 Hz control period and the one rule that turns
a joint target into a command the arm may execute (``clip_command``). ``dwamlib.sim`` applies it
to every simulated step, ``dwamlib.deploy.SafetyLayer`` to every command sent to a robot, so a
policy sees the same limits in simulation and on a real arm. ``limit_command`` adds the joint
acceleration and jerk limits of Franka's controller (``DDQ_MAX``, ``DDDQ_MAX``), which
``RealCore`` applies on a real arm and the evaluator on request. Also the layout of the privileged
target state the simulator records with every demonstration step (``PRIVILEGED_FIELDS``), which
the reference policies, the auxiliary target head and the probes read without MuJoCo.
"""

from __future__ import annotations

import numpy as np

CONTROL_HZ = 20
CONTROL_DT = 1.0 / CONTROL_HZ
JOINTS = 7
ACTION_DIM = JOINTS + 1  # an action: 7 joint position targets and the gripper command
# Franka FCI limits
Q_MAX = np.array([2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508])
Q_MIN = np.array([-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508])
DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
# the joint acceleration (rad/s^2) and jerk (rad/s^3) limits Franka's controller enforces:
# libfranka's kMaxJointAcceleration and kMaxJointJerk (include/franka/rate_limiting.h,
# https://github.com/frankaemika/libfranka/blob/master/include/franka/rate_limiting.h)
DDQ_MAX = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
DDDQ_MAX = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
# a ready pose with the hand pointing down over the workspace
HOME_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785398])

# the cameras' frame size (H, W), the simulator's and the datasets' default, unless a policy
# asks for finer frames (``Policy.image_size``)
DEFAULT_IMAGE_SIZE = (64, 64)

# the entries of dwamlib.sim.MovingTargetEnv.privileged_state(), in order
PRIVILEGED_FIELDS = (
    "target_x",
    "target_y",
    "target_z",
    "target_vx",
    "target_vy",
    "target_vz",
    "target_yaw_sin",
    "target_yaw_cos",
    "carrier_yaw_rate",
    "grip_x",
    "grip_y",
    "grip_z",
)


def relative_target(privileged: np.ndarray) -> np.ndarray:
    """(..., 6) the target's position relative to the grip point (m) and its velocity (m/s),
    from privileged states (..., 12) laid out as ``PRIVILEGED_FIELDS``."""
    p = np.asarray(privileged, np.float32)
    col = {f: i for i, f in enumerate(PRIVILEGED_FIELDS)}
    pos = p[..., [col[f"target_{a}"] for a in "xyz"]]
    grip = p[..., [col[f"grip_{a}"] for a in "xyz"]]
    vel = p[..., [col[f"target_v{a}"] for a in "xyz"]]
    return np.concatenate([pos - grip, vel], axis=-1)


def clip_command(
    target: np.ndarray,
    last: np.ndarray,
    *,
    q_min: np.ndarray = Q_MIN,
    q_max: np.ndarray = Q_MAX,
    dq_max: np.ndarray = DQ_MAX,
    dt: float = CONTROL_DT,
) -> tuple[np.ndarray, int, int]:
    """The joint command (7,) for one control period: ``target`` clipped to the position limits,
    then moved from ``last`` by at most ``dq_max * dt`` per joint. Returns (command, joints
    clipped to the position limits, joints clipped to the velocity limit). ``last`` is clipped
    to the position limits first, so the command always lies inside them."""
    target = np.asarray(target, dtype=np.float64)
    last = np.clip(np.asarray(last, dtype=np.float64), q_min, q_max)
    q = np.clip(target, q_min, q_max)
    step = dq_max * dt
    command = last + np.clip(q - last, -step, step)
    return (
        command,
        int(np.sum(q != target)),
        int(np.sum(np.abs(q - last) > step + 1e-12)),
    )


def limit_command(
    target: np.ndarray,
    last: np.ndarray,
    last_velocity: np.ndarray,
    last_acceleration: np.ndarray,
    *,
    q_min: np.ndarray = Q_MIN,
    q_max: np.ndarray = Q_MAX,
    dq_max: np.ndarray = DQ_MAX,
    ddq_max: np.ndarray = DDQ_MAX,
    dddq_max: np.ndarray = DDDQ_MAX,
    dt: float = CONTROL_DT,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joint command (7,) for one control period whose velocity, acceleration and jerk
    (by finite differences over the period, from the last command's ``last_velocity`` and
    ``last_acceleration``) stay within the FR3's limits, after ``clip_command``'s position
    limits. Like libfranka's ``limitRate`` for joint positions at the command rate, and with a
    braking bound: the speed towards the target never exceeds what the acceleration limit can
    stop, period by period, within the distance left, so the command does not overshoot (by a
    few mrad at most, from the discretisation).
    Returns (command, its velocity, its acceleration)."""
    target = np.clip(np.asarray(target, dtype=np.float64), q_min, q_max)
    last = np.clip(np.asarray(last, dtype=np.float64), q_min, q_max)
    v0 = np.asarray(last_velocity, dtype=np.float64)
    a0 = np.asarray(last_acceleration, dtype=np.float64)
    error = target - last
    v_want = error / dt
    # the fastest speed this period from which the arm can still stop at the target: braking
    # at ddq_max over whole periods covers v^2 / (2 a) + v dt / 2 from here on
    half = 0.5 * ddq_max * dt
    brake = -half + np.sqrt(half * half + 2.0 * ddq_max * np.abs(error))
    v_want = np.clip(v_want, -np.minimum(dq_max, brake), np.minimum(dq_max, brake))
    a_want = (v_want - v0) / dt
    a = a0 + np.clip(a_want - a0, -dddq_max * dt, dddq_max * dt)  # jerk
    a = np.clip(a, -ddq_max, ddq_max)  # acceleration
    v = np.clip(v0 + a * dt, -dq_max, dq_max)  # velocity
    q = np.clip(last + v * dt, q_min, q_max)  # position
    v = (q - last) / dt
    return q, v, (v - v0) / dt
