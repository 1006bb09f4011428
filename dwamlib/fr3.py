"""The FR3 facts that the runtime and the simulator share, without MuJoCo (DESIGN section 7).

The Franka FCI joint limits, the home pose, the 20 Hz control period and the one rule that turns
a joint target into a command the arm may execute (``clip_command``). ``dwamlib.sim`` applies it
to every simulated step, ``dwamlib.deploy.SafetyLayer`` to every command sent to a robot, so a
policy sees the same limits in simulation and on a real arm. Also the layout of the privileged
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
