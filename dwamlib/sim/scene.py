"""The MuJoCo scene of one task: table, FR3 + hand, cameras, lights, carrier and target.

Geom groups: 0 = scene (table, props, carrier, target), 2 = robot visual meshes, 3 = robot
collision meshes. Policy and dataset cameras draw groups 0 and 3 (about 1 ms a frame on the
software renderer), pictures and the viewer groups 0 and 2. Shadows are off (a shadow map costs
about 47 ms a frame on the software renderer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from dwamlib.choices import SHIFT_NAMES, check_names
from dwamlib.sim.robot import fr3_with_hand

TIMESTEP = 0.002  # s, physics
TABLE_TOP = 0.0  # the robot stands on the table top
CARRIER_JOINTS = ("carrier_x", "carrier_y", "carrier_z", "carrier_yaw")
DISC_JOINT = "carrier_spin"
CARRIER_ARMATURE = 1e4  # kg (m^2): makes the prescribed carrier effectively kinematic

# target geometry: name -> (collision half-sizes or radius, mass kg, rgba)
TARGET_KINDS = {
    "cube": dict(shape="box", size=(0.02, 0.02, 0.02), mass=0.08, rgba=(0.85, 0.15, 0.12, 1)),
    "ball": dict(shape="sphere", size=(0.03,), mass=0.057, rgba=(0.78, 0.92, 0.18, 1)),
    "snack": dict(shape="box", size=(0.035, 0.02, 0.014), mass=0.05, rgba=(0.95, 0.6, 0.1, 1)),
    "rat": dict(shape="box", size=(0.04, 0.016, 0.016), mass=0.06, rgba=(0.55, 0.55, 0.6, 1)),
    "car": dict(shape="box", size=(0.038, 0.02, 0.016), mass=0.07, rgba=(0.1, 0.35, 0.85, 1)),
}

# carrier geometry: top surface height above the platform origin and footprint half-sizes
CARRIER_KINDS = {
    "sled": dict(half=(0.045, 0.03, 0.003), rgba=(0.2, 0.2, 0.22, 1), walls=0.0),
    "belt": dict(half=(0.07, 0.055, 0.005), rgba=(0.12, 0.12, 0.12, 1), walls=0.0),
    "vehicle": dict(half=(0.06, 0.045, 0.008), rgba=(0.25, 0.25, 0.3, 1), walls=0.0, wheels=True),
    "cradle": dict(half=(0.045, 0.04, 0.004), rgba=(0.45, 0.3, 0.15, 1), walls=0.012),
    "tray": dict(half=(0.075, 0.075, 0.004), rgba=(0.3, 0.45, 0.35, 1), walls=0.014),
    "turntable": dict(radius=0.18, height=0.012, rgba=(0.18, 0.18, 0.2, 1)),
}


@dataclass(frozen=True)
class VisualStyle:
    """Colours and lights; visual shifts change these and nothing physical."""

    table_rgba: tuple = (0.62, 0.58, 0.52, 1.0)
    floor_rgba: tuple = (0.25, 0.3, 0.35, 1.0)
    wall_rgba: tuple = (0.75, 0.78, 0.8, 1.0)
    target_rgba: tuple | None = None  # None: the target kind's own colour
    light_diffuse: tuple = (0.7, 0.7, 0.7)
    light_dir: tuple = (0.0, 0.3, -1.0)
    ambient: tuple = (0.35, 0.35, 0.35)


VISUAL_SHIFTS = {
    None: VisualStyle(),
    "background": VisualStyle(
        table_rgba=(0.2, 0.32, 0.5, 1.0),
        floor_rgba=(0.45, 0.3, 0.18, 1.0),
        wall_rgba=(0.35, 0.5, 0.3, 1.0),
    ),
    "object_color": VisualStyle(target_rgba=(0.15, 0.75, 0.85, 1.0)),
    "lighting": VisualStyle(
        light_diffuse=(1.0, 0.85, 0.6), light_dir=(0.6, -0.4, -0.7), ambient=(0.12, 0.1, 0.1)
    ),
}


# the evaluation's shifts and the CLI's choices (dwamlib.choices, which the parsers import
# without MuJoCo) are these styles' names
check_names("sim.scene.VISUAL_SHIFTS", (k for k in VISUAL_SHIFTS if k is not None), SHIFT_NAMES)


def random_style(rng: np.random.Generator) -> VisualStyle:
    """A randomised scene (domain randomisation, as the paper's randomised training episodes;
    a lever of issue 15, not the paper's protocol): table, floor and wall colours uniform in
    [0.1, 0.9] per channel, the key light's colour in [0.4, 1.0] per channel, its direction
    anywhere from above (x, y in [-0.7, 0.7], z in [-1, -0.6]), the ambient light grey-ish in
    [0.08, 0.45]. The target keeps its kind's colour (the instruction names the object). Every
    style of ``VISUAL_SHIFTS`` lies inside these ranges."""
    u = rng.uniform
    return VisualStyle(
        table_rgba=(*u(0.1, 0.9, 3), 1.0),
        floor_rgba=(*u(0.1, 0.9, 3), 1.0),
        wall_rgba=(*u(0.1, 0.9, 3), 1.0),
        light_diffuse=tuple(u(0.4, 1.0, 3)),
        light_dir=(u(-0.7, 0.7), u(-0.7, 0.7), u(-1.0, -0.6)),
        ambient=tuple(np.clip(u(0.08, 0.45) + u(-0.03, 0.03, 3), 0.08, 0.45)),
    )


def _lookat_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera at ``pos`` looking at ``target`` (camera looks along -z)."""
    pos, target, up = (np.asarray(v, float) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    mat = np.stack([right, cam_up, back], axis=1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat


CAMERAS = {
    # name: (position, look-at point, vertical field of view in degrees)
    "head": ((0.92, 0.0, 0.78), (0.5, 0.0, 0.0), 48.0),
    "side": ((0.5, -0.85, 0.42), (0.5, 0.0, 0.04), 55.0),
}


def _add_target(world: mujoco.MjsBody, kind: str, style: VisualStyle) -> None:
    spec = TARGET_KINDS[kind]
    body = world.add_body(name="target")
    body.add_freejoint(name="target_free")
    rgba = list(style.target_rgba or spec["rgba"])
    common = dict(group=0, rgba=rgba, friction=[1.2, 0.01, 0.0005], condim=4, solref=[0.004, 1])
    if spec["shape"] == "sphere":
        body.add_geom(
            name="target_geom",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[spec["size"][0], 0, 0],
            mass=spec["mass"],
            **{**common, "condim": 6, "friction": [1.2, 0.02, 0.002]},
        )
    else:
        body.add_geom(
            name="target_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(spec["size"]),
            mass=spec["mass"],
            **common,
        )
    # visual details (no collision): a darker stripe marks the long axis
    if kind in ("rat", "car"):
        sx, sy, sz = spec["size"]
        dark = [0.5 * c for c in rgba[:3]] + [1.0]
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[sx * 0.6, sy * 1.02, sz * 0.35],
            pos=[0, 0, sz * 0.4],
            rgba=dark,
            contype=0,
            conaffinity=0,
            group=0,
            mass=0,
        )


def _add_carrier(world: mujoco.MjsBody, kind: str) -> float:
    """The carrier platform with its prescribed joints; returns the top surface height."""
    # The carrier's joints are prescribed (pose and velocity written every few physics steps).
    # A large armature and gravity compensation make it kinematic in between: contact forces
    # from the target or the robot cannot push it off its path.
    base = world.add_body(name="carrier", pos=[0, 0, 0], gravcomp=1.0)
    for name, axis in zip(CARRIER_JOINTS[:3], np.eye(3), strict=True):
        base.add_joint(
            name=name,
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=list(axis),
            damping=0,
            armature=CARRIER_ARMATURE,
        )
    base.add_joint(
        name=CARRIER_JOINTS[3],
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0, 0, 1],
        armature=CARRIER_ARMATURE,
    )
    spec = CARRIER_KINDS[kind]
    grey = [0.3, 0.3, 0.32, 1]
    if kind == "turntable":
        r, h = spec["radius"], spec["height"]
        base.add_geom(
            name="carrier_base_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[r * 0.55, h * 0.5, 0],
            pos=[0, 0, h * 0.5],
            rgba=grey,
            mass=2.0,
        )
        disc = base.add_body(name="carrier_disc", pos=[0, 0, h], gravcomp=1.0)
        disc.add_joint(
            name=DISC_JOINT,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            armature=CARRIER_ARMATURE,
        )
        disc.add_geom(
            name="carrier_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[r, 0.004, 0],
            pos=[0, 0, 0.004],
            rgba=list(spec["rgba"]),
            mass=1.0,
            friction=[1.2, 0.01, 0.0005],
        )
        # spokes so that the spin is visible in the head camera
        for k in range(3):
            a = k * math.pi / 3
            disc.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[r * 0.98, 0.006, 0.0005],
                pos=[0, 0, 0.0082],
                euler=[0, 0, a],
                rgba=[0.85, 0.85, 0.8, 1],
                contype=0,
                conaffinity=0,
                mass=0,
            )
        return h + 0.008
    hx, hy, hz = spec["half"]
    lift = 0.012 if spec.get("wheels") else 0.0
    base.add_geom(
        name="carrier_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, hz],
        pos=[0, 0, lift + hz],
        rgba=list(spec["rgba"]),
        mass=1.0,
        friction=[1.2, 0.01, 0.0005],
    )
    top = lift + 2 * hz
    if spec.get("wheels"):
        for sx in (-1, 1):
            for sy in (-1, 1):
                base.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    size=[0.012, 0.006, 0],
                    pos=[sx * hx * 0.7, sy * (hy + 0.006), 0.012],
                    euler=[math.pi / 2, 0, 0],
                    rgba=[0.05, 0.05, 0.05, 1],
                    contype=0,
                    conaffinity=0,
                    mass=0,
                )
    w = spec.get("walls", 0.0)
    if w:
        t = 0.004
        for name, size, pos in (
            ("wall_px", [t, hy, w / 2], [hx - t, 0, top + w / 2]),
            ("wall_nx", [t, hy, w / 2], [-hx + t, 0, top + w / 2]),
            ("wall_py", [hx, t, w / 2], [0, hy - t, top + w / 2]),
            ("wall_ny", [hx, t, w / 2], [0, -hy + t, top + w / 2]),
        ):
            base.add_geom(
                name=f"carrier_{name}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=size,
                pos=pos,
                rgba=[0.8 * c for c in spec["rgba"][:3]] + [1],
                mass=0.1,
            )
    return top


def build_scene(
    target: str,
    carrier: str,
    style: VisualStyle | None = None,
    props: list[dict] | None = None,
    wrist_camera: bool = False,
) -> tuple[mujoco.MjModel, float]:
    """Compile the scene of one task. Returns the model and the carrier's top-surface height."""
    if target not in TARGET_KINDS:
        raise ValueError(f"unknown target kind {target!r}; expected one of {sorted(TARGET_KINDS)}")
    if carrier not in CARRIER_KINDS:
        raise ValueError(f"unknown carrier {carrier!r}; expected one of {sorted(CARRIER_KINDS)}")
    style = style or VisualStyle()
    spec = fr3_with_hand()
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.quality.shadowsize = 0
    spec.visual.headlight.ambient = list(style.ambient)
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
    spec.visual.headlight.specular = [0, 0, 0]
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.quality.offsamples = 0  # no multisampling: 1 ms a frame saved on llvmpipe
    spec.stat.center = [0.45, 0.0, 0.2]
    spec.stat.extent = 1.0

    world = spec.worldbody
    world.add_light(
        name="key",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        castshadow=False,
        pos=[0.5, 0, 2.0],
        dir=list(style.light_dir),
        diffuse=list(style.light_diffuse),
    )
    world.add_light(
        name="fill",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        castshadow=False,
        pos=[1.5, 1.0, 1.5],
        dir=[-0.6, -0.4, -0.7],
        diffuse=[0.25, 0.25, 0.25],
    )
    # the floor is a plain box: a textured plane costs about 0.5 ms a frame on llvmpipe
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[2.5, 2.5, 0.01],
        pos=[0, 0, -0.76],
        rgba=list(style.floor_rgba),
        group=0,
        contype=0,
        conaffinity=0,
    )
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.65, 0.6, 0.02],
        pos=[0.45, 0, TABLE_TOP - 0.02],
        rgba=list(style.table_rgba),
        group=0,
        friction=[0.8, 0.01, 0.0005],
    )
    world.add_geom(
        name="wall",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.02, 1.5, 0.8],
        pos=[-0.45, 0, 0.0],
        rgba=list(style.wall_rgba),
        group=0,
        contype=0,
        conaffinity=0,
    )
    for i, p in enumerate(props or []):  # static visual props (rails, belt frames)
        world.add_geom(name=f"prop{i}", contype=0, conaffinity=0, group=0, **p)
    for name, (pos, look, fovy) in CAMERAS.items():
        world.add_camera(name=name, pos=list(pos), quat=list(_lookat_quat(pos, look)), fovy=fovy)
    if wrist_camera:
        hand = spec.body("hand_hand") if _has_body(spec, "hand_hand") else spec.body("hand")
        hand.add_camera(
            name="wrist", pos=[0.05, 0, 0.02], euler=[0, math.pi, -math.pi / 2], fovy=70
        )
    top = _add_carrier(world, carrier)
    _add_target(world, target, style)
    spec.add_exclude(bodyname1="world", bodyname2="fr3_link0")
    spec.add_exclude(bodyname1="world", bodyname2="base")
    return spec.compile(), top


def _has_body(spec: mujoco.MjSpec, name: str) -> bool:
    try:
        return spec.body(name) is not None
    except Exception:
        return False
