"""The FR3 arm with the Franka hand, loaded from MuJoCo Menagerie (the paper's Section 5.1 and
appendix "Real-World Task Suite").

The arm and the hand come from the ``mujoco-menagerie`` package (``franka_fr3`` and the
``franka_emika_panda`` hand). With ``MENAGERIE_ROOT`` set it reads a local copy; without it the
package downloads the models on first use. The hand is mounted at the FR3's ``attachment_site``
rotated -45 degrees about z, as in ``franka_description`` and Menagerie's ``panda.xml``.

Changes to the Menagerie model, and why:
- every robot body gets ``gravcomp=1``: the real FR3's controller compensates gravity, and without
  it the position servos sag by millimetres;
- joint ranges are set to the FCI limits (Menagerie uses the tighter URDF limits); commands are
  clipped to the FCI position and velocity limits by ``dwamlib.fr3.clip_command``;
- a ``grip`` site between the fingertips is the end-effector point for IK and metrics.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

# the FCI limits and the home pose live in dwamlib.fr3 (shared with the runtime, no MuJoCo)
from dwamlib.fr3 import DQ_MAX, HOME_Q, Q_MAX, Q_MIN  # noqa: F401

JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
HAND_MOUNT_QUAT = np.array([0.9238795, 0.0, 0.0, -0.3826834])  # -45 degrees about z
FINGER_MAX = 0.04  # m per finger: the hand opens 8 cm
GRIP_SITE = "grip"
HAND_PREFIX = "hand_"


class MenagerieUnavailable(RuntimeError):
    """The FR3 or hand model could not be loaded."""


_SPEC_CACHE: dict[str, tuple[mujoco.MjSpec, mujoco.MjSpec]] = {}


def _load_specs() -> tuple[mujoco.MjSpec, mujoco.MjSpec]:
    """Fresh copies of the arm and hand specs (read from disk once per process)."""
    key = os.environ.get("MENAGERIE_ROOT", "")
    if key not in _SPEC_CACHE:
        _SPEC_CACHE[key] = _read_specs()
    arm, hand = _SPEC_CACHE[key]
    return arm.copy(), hand.copy()


def _read_specs() -> tuple[mujoco.MjSpec, mujoco.MjSpec]:
    try:
        import mujoco_menagerie as menagerie
    except ImportError as e:  # pragma: no cover - a dependency in environment.txt
        raise MenagerieUnavailable(
            "the 'mujoco-menagerie' package is not installed: pip install -r environment.txt"
        ) from e
    try:
        arm = menagerie.get("franka_fr3").spec("fr3")
        hand = menagerie.get("franka_emika_panda").spec("hand")
    except Exception as e:
        root = os.environ.get("MENAGERIE_ROOT")
        where = (
            f"MENAGERIE_ROOT={root} does not hold franka_fr3/ and franka_emika_panda/"
            if root
            else "MENAGERIE_ROOT is not set and the download failed"
        )
        raise MenagerieUnavailable(
            f"could not load the FR3 model ({where}): {e}. Point MENAGERIE_ROOT at a copy of "
            "MuJoCo Menagerie (for example a clone of google-deepmind/mujoco_menagerie), or allow "
            "the mujoco-menagerie package to download it once."
        ) from e
    return arm, hand


def fr3_with_hand() -> mujoco.MjSpec:
    """An ``MjSpec`` of the FR3 with the Franka hand attached, ready to be added to a scene."""
    arm, hand = _load_specs()
    site = arm.site("attachment_site")
    mounted = site.attach_body(hand.body("hand"), HAND_PREFIX, "")
    mounted.quat = HAND_MOUNT_QUAT.copy()
    # the grip point: between the fingertip pads, 10.3 cm below the hand's mounting plane
    mounted.add_site(
        name=GRIP_SITE, pos=[0.0, 0.0, 0.1034], size=[0.006, 0, 0], rgba=[1, 0, 0, 0.0], group=4
    )
    for i, name in enumerate(JOINT_NAMES):
        arm.joint(name).range = [Q_MIN[i], Q_MAX[i]]
    for body in arm.bodies:
        body.gravcomp = 1.0
    for geom in arm.geoms:  # collision meshes are what the cheap cameras draw: give them colour
        if geom.contype or geom.conaffinity:
            if geom.group == 3:
                geom.rgba = [0.92, 0.92, 0.94, 1.0]
    return arm


def joint_ids(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """qpos and dof addresses of the seven arm joints."""
    jids = [model.joint(n).id for n in JOINT_NAMES]
    return (
        np.array([model.jnt_qposadr[j] for j in jids]),
        np.array([model.jnt_dofadr[j] for j in jids]),
    )
