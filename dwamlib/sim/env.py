"""The moving-target environment: ``make_env(task, ...)``, ``reset``, ``step``, ``advance``.

Control is 20 Hz joint-position targets for the seven FR3 joints plus a gripper command in [0, 1]
(1 = open). Commands are clipped to the FCI joint limits and joint-velocity limits (counted in
``StepInfo``) and interpolated linearly over the 25 physics steps of a control period, as a robot's
own interpolator would. The carrier's joints are prescribed at every physics step from its
trajectory, so the target rides on it by contact and friction.

Clocks: ``"frozen"`` freezes the world while the policy infers (``advance`` does nothing: DOMINO's
protocol); ``"realtime"`` lets the world run on during ``advance(seconds)``, with the robot holding
its last command, which is what breaks slow synchronous policies on a real robot.

Success (the paper's Section 5.1 and appendix "Real-World Task Suite"): the target is held by both
fingers, at least 0.03 m above its carrier
and touching nothing else, for 0.5 s, within 30 s and without a collision reset. The manipulation
score is ``MS = RC x penalties`` with RC = 100 on success and ``100 clip((d0 - dT) / d0, 0, 1)``
otherwise, x0.5 if the target left the workspace, x0.8 per object hit.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from dwamlib.choices import RANDOMISED, SCENE_CHOICES
from dwamlib.fr3 import (  # noqa: F401
    CONTROL_DT,
    CONTROL_HZ,
    DEFAULT_IMAGE_SIZE,
    HOME_Q,
    PRIVILEGED_FIELDS,
    Q_MAX,
    Q_MIN,
    clip_command,
)
from dwamlib.sim.robot import FINGER_MAX, GRIP_SITE, joint_ids
from dwamlib.sim.scene import (
    CARRIER_JOINTS,
    DISC_JOINT,
    TARGET_KINDS,
    TIMESTEP,
    VISUAL_SHIFTS,
    build_scene,
    random_style,
)
from dwamlib.sim.tasks import TaskParams, TaskSpec, get_task, sample_params
from dwamlib.sim.trajectories import Workspace

SUBSTEPS = round(CONTROL_DT / TIMESTEP)
CONTACT_EVERY = 5
EPISODE_SECONDS = 30.0
LIFT_HEIGHT = 0.03  # m above the carrier
HOLD_SECONDS = 0.5
COLLISION_FORCE = 60.0  # N: a contact of the robot with the table or carrier above this resets
HIT_FORCE = 1.0  # N: a touch of the carrier counts as an object hit
_ROBOT, _LEFT, _RIGHT, _TARGET, _CARRIER, _TABLE = 1, 2, 4, 8, 16, 32
FAILURE_REASONS = (
    "timing_error",
    "spatial_misalignment",
    "tracking_loss",
    "slip_after_contact",
    "other",
)


CLOCKS = ("frozen", "realtime")


def check_clock(clock: str) -> str:
    """The clock by its name; refuses anything else (the name ``sync`` belongs to the execution
    mode of ``dwamlib.rtc.EXECUTIONS``; the frozen clock was called so before)."""
    if clock == "sync":
        raise ValueError(
            "clock='sync' is now clock='frozen' (the world frozen while the policy infers); "
            "'sync' names the synchronous execution mode"
        )
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
    return clock


@dataclass(frozen=True)
class Observation:
    images: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8
    state: np.ndarray  # (8,) 7 joint positions (rad) + gripper opening in [0, 1]
    time: float  # s since reset
    instruction: str


@dataclass(frozen=True)
class StepInfo:
    success: bool
    lifted: bool
    manipulation_score: float
    failure_reason: str | None  # set when the episode ended without success
    collided: bool
    done: bool
    clipped_position: int = 0  # joints clipped to position limits this step
    clipped_velocity: int = 0  # joints clipped to velocity limits this step
    object_hits: int = 0


class MovingTargetEnv:
    """One task's simulator. Create with ``make_env``."""

    def __init__(
        self,
        task: str | TaskSpec,
        *,
        seed: int | None = None,
        clock: str = "frozen",
        visual_shift: str | None = None,
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        cameras: tuple[str, ...] = ("head", "side"),
        trajectory: str | None = None,
        instructions: str = "train",
        wrist_camera: bool = False,
    ):
        self.task = task if isinstance(task, TaskSpec) else get_task(task)
        clock = check_clock(clock)
        if visual_shift is not None and visual_shift not in SCENE_CHOICES:
            raise ValueError(
                f"visual_shift must be None or one of {list(SCENE_CHOICES)}, got {visual_shift!r}"
            )
        if instructions not in ("train", "held_out"):
            raise ValueError(f"instructions must be 'train' or 'held_out', got {instructions!r}")
        if len(image_size) != 2 or not all(isinstance(s, int) and s >= 8 for s in image_size):
            raise ValueError(f"image_size must be (height, width) >= 8, got {image_size!r}")
        # asking for the wrist camera mounts it (on the FR3 hand; it has no mass)
        wrist_camera = bool(wrist_camera) or "wrist" in cameras
        cams = ("head", "side") + (("wrist",) if wrist_camera else ())
        for c in cameras:
            if c not in cams:
                raise ValueError(f"unknown camera {c!r}; available: {cams}")
        self.clock, self.visual_shift, self.trajectory = clock, visual_shift, trajectory
        self.image_size, self.cameras, self.instruction_split = (
            image_size,
            tuple(cameras),
            instructions,
        )
        self._wrist = wrist_camera
        self._model_for_props: tuple | None = None
        self.model: mujoco.MjModel | None = None
        self._renderers: dict = {}
        self.workspace = Workspace()
        self._seed = 0 if seed is None else seed
        self._needs_reset = True

    # ----------------------------------------------------------------------------------------
    # building and resetting
    # ----------------------------------------------------------------------------------------

    def _build(self, params: TaskParams) -> None:
        props = self.task.props(params)
        if self.visual_shift == RANDOMISED:  # the episode's own scene, from its seed
            style = random_style(np.random.default_rng([len(self.task.name), self._seed, 23]))
        else:
            style = VISUAL_SHIFTS[self.visual_shift]
        key = repr((props, style))
        if self.model is not None and key == self._model_for_props:
            return
        self.close()
        self.model, self.carrier_top = build_scene(
            self.task.target, self.task.carrier, style, props, wrist_camera=self._wrist
        )
        self._model_for_props = key
        m = self.model
        self.data = mujoco.MjData(m)
        self._scratch = mujoco.MjData(m)
        self._qadr, self._dadr = joint_ids(m)
        self._carrier_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in CARRIER_JOINTS])
        self._carrier_v = np.array([m.jnt_dofadr[m.joint(n).id] for n in CARRIER_JOINTS])
        self._has_disc = self.task.carrier == "turntable"
        if self._has_disc:
            j = m.joint(DISC_JOINT).id
            self._disc_q, self._disc_v = m.jnt_qposadr[j], m.jnt_dofadr[j]
        j = m.joint("target_free").id
        self._tq, self._tv = m.jnt_qposadr[j], m.jnt_dofadr[j]
        self._finger_q = np.array(
            [m.jnt_qposadr[m.joint(f"hand_finger_joint{i}").id] for i in (1, 2)]
        )
        self._grip = m.site(GRIP_SITE).id
        self._target_body = m.body("target").id
        bodies_of = m.geom_bodyid

        def geoms_under(root: str) -> np.ndarray:
            rid = m.body(root).id
            out = []
            for g in range(m.ngeom):
                b = bodies_of[g]
                while b != 0 and b != rid:
                    b = m.body_parentid[b]
                if b == rid:
                    out.append(g)
            return np.array(out, int)

        self._robot_geoms = geoms_under("base")
        self._left = geoms_under("hand_left_finger")
        self._right = geoms_under("hand_right_finger")
        self._target_geoms = geoms_under("target")
        self._carrier_geoms = geoms_under("carrier")
        flags = np.zeros(m.ngeom, np.int64)
        flags[self._robot_geoms] |= _ROBOT
        flags[self._left] |= _LEFT
        flags[self._right] |= _RIGHT
        flags[self._target_geoms] |= _TARGET
        flags[self._carrier_geoms] |= _CARRIER
        flags[m.geom("table").id] |= _TABLE
        self._geom_flags = flags
        spec = TARGET_KINDS[self.task.target]
        self.target_half_height = spec["size"][0] if spec["shape"] == "sphere" else spec["size"][2]

    def reset(self, seed: int | None = None, start_q: np.ndarray | None = None) -> Observation:
        """Start an episode; the same seed gives the same episode. ``start_q`` (7,) starts the
        arm elsewhere than the home pose (clipped to the joint limits): demonstrations from
        varied starts; evaluation always starts at home."""
        if seed is not None:
            self._seed = seed
        self.params = sample_params(self.task, self._seed, self.trajectory)
        self._build(self.params)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q0 = HOME_Q if start_q is None else np.clip(np.asarray(start_q, float), Q_MIN, Q_MAX)
        if q0.shape != (7,) or not np.isfinite(q0).all():
            raise ValueError(f"start_q must be 7 finite joint positions, got {start_q!r}")
        d.qpos[self._qadr] = q0
        d.qpos[self._finger_q] = FINGER_MAX
        d.ctrl[:7] = q0
        d.ctrl[7] = 255.0
        self._command = q0.copy()
        self._gripper = 1.0
        self.time = 0.0
        self._substep = 0
        self._set_carrier(0.0)
        self._place_target()
        mujoco.mj_forward(m, d)
        rng = np.random.default_rng([len(self.task.name), self._seed, 11])
        pool = (
            self.task.instructions
            if self.instruction_split == "train"
            else self.task.held_out_instructions
        )
        self.instruction = pool[int(rng.integers(len(pool)))]
        self._d0 = float(np.linalg.norm(self.ee_position() - self.target_position()))
        self._touch = (False, False, False)  # (left finger, right finger, anything else) on target
        self._hold = 0
        self._hits = 0
        self._touching_carrier = False
        self._ever_grasped = False
        self._left_workspace = False
        self._collided = False
        self._close_events: list[dict] = []
        self._done = False
        self._success = False
        self._failure: str | None = None
        self._needs_reset = False
        return self.observe()

    def _carrier_state(self, t: float):
        return self.params.trajectory.state(t)

    def _set_carrier(self, t: float) -> None:
        s = self._carrier_state(t)
        d = self.data
        d.qpos[self._carrier_q[:3]] = s.pos
        d.qpos[self._carrier_q[3]] = s.yaw
        d.qvel[self._carrier_v[:3]] = s.vel
        d.qvel[self._carrier_v[3]] = s.yaw_rate
        if self._has_disc:
            d.qpos[self._disc_q] = s.spin
            d.qvel[self._disc_v] = s.spin_rate

    def _place_target(self) -> None:
        s = self._carrier_state(0.0)
        ox, oy = self.params.target_offset
        ang = s.yaw + s.spin
        c, sn = math.cos(ang), math.sin(ang)
        r = np.array([c * ox - sn * oy, sn * ox + c * oy, 0.0])
        pos = s.pos + r + np.array([0, 0, self.carrier_top + self.target_half_height + 2e-4])
        yaw = ang + self.params.target_yaw
        d = self.data
        d.qpos[self._tq : self._tq + 3] = pos
        d.qpos[self._tq + 3 : self._tq + 7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        w = s.yaw_rate + s.spin_rate
        d.qvel[self._tv : self._tv + 3] = s.vel + np.cross([0, 0, w], r)
        d.qvel[self._tv + 3 : self._tv + 6] = [0, 0, w]

    # ----------------------------------------------------------------------------------------
    # privileged state (for the expert, metrics and the viewer)
    # ----------------------------------------------------------------------------------------

    def ee_position(self) -> np.ndarray:
        return self.data.site_xpos[self._grip].copy()

    def target_position(self) -> np.ndarray:
        return self.data.xpos[self._target_body].copy()

    def target_yaw(self) -> float:
        q = self.data.xquat[self._target_body]
        return math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))

    def target_velocity(self) -> np.ndarray:
        return self.data.qvel[self._tv : self._tv + 3].copy()

    def privileged_state(self) -> np.ndarray:
        """What no policy may see, as one vector (PRIVILEGED_FIELDS): the target's position and
        velocity (m, m/s, world frame), its yaw as (sin, cos), the yaw rate of what carries it
        (rad/s: the carrier's turn plus a turntable's spin) and the grip point's position (m).
        Recorded with every demonstration step; the reference policies of ``dwamlib.baselines``
        read it (a ceiling, not a method)."""
        s = self._carrier_state(self.time)
        yaw = self.target_yaw()
        return np.concatenate(
            [
                self.target_position(),
                self.target_velocity(),
                [math.sin(yaw), math.cos(yaw), s.yaw_rate + s.spin_rate],
                self.ee_position(),
            ]
        ).astype(np.float32)

    def predict_target(self, dt: float) -> tuple[np.ndarray, float]:
        """Where the target will be in ``dt`` seconds if it stays put on its carrier.

        Uses the carrier's true trajectory (privileged): the target's current pose is expressed in
        the carrier (or disc) frame and carried forward.
        """
        now, fut = self._carrier_state(self.time), self._carrier_state(self.time + dt)
        a0, a1 = now.yaw + now.spin, fut.yaw + fut.spin
        rel = self.target_position() - now.pos
        c, s = math.cos(a1 - a0), math.sin(a1 - a0)
        rot = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        return fut.pos + rot, self.target_yaw() + (a1 - a0)

    def lift(self) -> float:
        """Height of the target above its resting height on the carrier, m."""
        s = self._carrier_state(self.time)
        rest = s.pos[2] + self.carrier_top + self.target_half_height
        return float(self.data.xpos[self._target_body][2] - rest)

    # ----------------------------------------------------------------------------------------
    # stepping
    # ----------------------------------------------------------------------------------------

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (8,):
            raise ValueError(
                f"action must have shape (8,): 7 joint targets + gripper, got {a.shape}"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        return a

    def step(self, action) -> tuple[Observation, StepInfo]:
        """Apply one 20 Hz command: (8,) = 7 joint position targets (rad) + gripper (1 = open)."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode is over; call reset()")
        a = self._check_action(action)
        q_new, clipped_pos, clipped_vel = clip_command(a[:7], self._command)
        grip = float(np.clip(a[7], 0.0, 1.0))
        if self._gripper >= 0.5 > grip:
            self._record_close()
        q_old = self._command
        for i in range(SUBSTEPS):
            frac = (i + 1) / SUBSTEPS
            self.data.ctrl[:7] = q_old + frac * (q_new - q_old)
            self.data.ctrl[7] = 255.0 * grip
            # contacts are checked every CONTACT_EVERY physics steps (100 Hz) and at the end
            self._physics_step(i % CONTACT_EVERY == CONTACT_EVERY - 1 or i == SUBSTEPS - 1)
            if self._collided:
                break
        self._command, self._gripper = q_new, grip
        info = self._evaluate(clipped_pos, clipped_vel)
        return self.observe(), info

    def advance(self, seconds: float) -> StepInfo | None:
        """Under the realtime clock, let the world run on for ``seconds`` with the robot holding
        its last command (the policy is thinking); returns the episode's state afterwards. Does
        nothing (and returns None) under the frozen clock or once the episode is over."""
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"seconds must be finite and >= 0, got {seconds!r}")
        if self.clock == "frozen" or self._done or seconds == 0:
            return None
        n = int(round(seconds / TIMESTEP))
        self.data.ctrl[:7] = self._command
        for i in range(n):
            self._physics_step(i % CONTACT_EVERY == CONTACT_EVERY - 1 or i == n - 1)
            if self._collided:
                break
        return self._evaluate(0, 0)

    def _physics_step(self, check_contacts: bool = True) -> None:
        # the carrier is re-prescribed every CONTACT_EVERY steps; in between it coasts on the
        # prescribed velocity (its armature makes it kinematic)
        if self._substep % CONTACT_EVERY == 0:
            self._set_carrier(self.time)
        self._substep += 1
        mujoco.mj_step(self.model, self.data)
        self.time += TIMESTEP
        if check_contacts:
            self._contacts()

    def _contacts(self) -> None:
        d = self.data
        n = d.ncon
        if n == 0:
            self._touch = (False, False, False)
            self._touching_carrier = False
            return
        c1 = self._geom_flags[d.contact.geom1[:n]]
        c2 = self._geom_flags[d.contact.geom2[:n]]
        rob1, rob2 = (c1 & _ROBOT) > 0, (c2 & _ROBOT) > 0
        env1, env2 = (c1 & (_CARRIER | _TABLE)) > 0, (c2 & (_CARRIER | _TABLE)) > 0
        hit = np.flatnonzero((rob1 & env2) | (rob2 & env1))
        touching = False
        if hit.size:
            force = np.zeros(6)
            for i in hit:
                mujoco.mj_contactForce(self.model, d, int(i), force)
                f = abs(force[0])
                if f > COLLISION_FORCE:
                    self._collided = True
                other = c2[i] if rob1[i] else c1[i]
                if f > HIT_FORCE and other & _CARRIER:
                    touching = True
        if touching and not self._touching_carrier:
            self._hits += 1
        self._touching_carrier = touching
        t1, t2 = (c1 & _TARGET) > 0, (c2 & _TARGET) > 0
        left = np.any((t1 & ((c2 & _LEFT) > 0)) | (t2 & ((c1 & _LEFT) > 0)))
        right = np.any((t1 & ((c2 & _RIGHT) > 0)) | (t2 & ((c1 & _RIGHT) > 0)))
        other_t = np.any((t1 & ((c2 & _ROBOT) == 0)) | (t2 & ((c1 & _ROBOT) == 0)))
        self._touch = (bool(left), bool(right), bool(other_t))

    def grasped(self) -> bool:
        """Both fingers touch the target."""
        left, right, _ = self._touch
        return left and right

    def _record_close(self) -> None:
        """Log where the target was, relative to the grip point, when the gripper closed."""
        rel = self.target_position() - self.ee_position()
        v = self.target_velocity()[:2]
        sp = np.linalg.norm(v)
        u = v / sp if sp > 1e-6 else np.array([1.0, 0.0])
        along = float(rel[:2] @ u)
        across = float(np.hypot(rel[:2] @ np.array([-u[1], u[0]]), rel[2]))
        self._close_events.append(
            dict(
                time=self.time,
                along=along,
                across=across,
                distance=float(np.linalg.norm(rel[:2])),
                height=float(rel[2]),
            )
        )

    @property
    def close_events(self) -> list[dict]:
        """Every closing of the gripper this episode (a command crossing 0.5 downwards): the
        time (s) and where the target was relative to the grip point (m): along and across its
        motion, the horizontal distance and the height (the target's centre minus the grip
        point's: below it, negative)."""
        return [dict(e) for e in self._close_events]

    def _evaluate(self, clipped_pos: int, clipped_vel: int) -> StepInfo:
        lift = self.lift()
        left, right, other = self._touch
        held = left and right and not other
        if left and right and lift > 0.005:
            self._ever_grasped = True
        lifted = held and lift >= LIFT_HEIGHT
        self._hold = self._hold + 1 if lifted else 0
        tp = self.target_position()
        if not self.workspace.contains(tp, margin=0.08) or tp[2] < -0.05:
            self._left_workspace = True
        if self._hold >= round(HOLD_SECONDS / CONTROL_DT):
            self._success = True
        timeout = self.time >= EPISODE_SECONDS - 1e-9
        done = self._success or self._collided or self._left_workspace or timeout
        if done and not self._success and self._failure is None:
            self._failure = self._classify_failure()
        self._done = done
        return StepInfo(
            success=self._success,
            lifted=lifted,
            manipulation_score=self.manipulation_score(),
            failure_reason=self._failure if done and not self._success else None,
            collided=self._collided,
            done=done,
            clipped_position=clipped_pos,
            clipped_velocity=clipped_vel,
            object_hits=self._hits,
        )

    def _classify_failure(self) -> str:
        if self._left_workspace:
            return "tracking_loss"
        if self._ever_grasped:
            return "slip_after_contact"
        if self._close_events:
            e = self._close_events[-1]
            return "timing_error" if abs(e["along"]) > e["across"] else "spatial_misalignment"
        return "other"

    def manipulation_score(self) -> float:
        if self._success:
            rc = 100.0
        else:
            dt = float(np.linalg.norm(self.ee_position() - self.target_position()))
            rc = 100.0 * float(np.clip((self._d0 - dt) / max(self._d0, 1e-9), 0.0, 1.0))
        if self._left_workspace:
            rc *= 0.5
        return rc * 0.8**self._hits

    # ----------------------------------------------------------------------------------------
    # observation and rendering
    # ----------------------------------------------------------------------------------------

    def state(self) -> np.ndarray:
        q = self.data.qpos[self._qadr]
        opening = float(np.clip(self.data.qpos[self._finger_q].sum() / (2 * FINGER_MAX), 0, 1))
        return np.concatenate([q, [opening]]).astype(np.float32)

    def observe(self) -> Observation:
        images = {c: self.render(c) for c in self.cameras}
        return Observation(images, self.state(), self.time, self.instruction)

    def _renderer(self, size: tuple[int, int]) -> mujoco.Renderer:
        # an OpenGL context belongs to the thread that made it: one renderer per thread
        key = (size, threading.get_ident())
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, size[0], size[1])
        return self._renderers[key]

    def render(
        self, camera: str = "head", size: tuple[int, int] | None = None, pretty: bool = False
    ) -> np.ndarray:
        """(H, W, 3) uint8 from a named camera. ``pretty`` draws the robot's visual meshes."""
        size = tuple(size or self.image_size)
        r = self._renderer(size)
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 0
        opt.geomgroup[0] = 1
        opt.geomgroup[2 if pretty else 3] = 1
        r.update_scene(self.data, camera=camera, scene_option=opt)
        return r.render().copy()

    @property
    def done(self) -> bool:
        return self._done

    def release_renderers(self) -> None:
        """Close the renderers the calling thread made (before that thread ends)."""
        me = threading.get_ident()
        for key in [k for k in self._renderers if k[1] == me]:
            self._renderers.pop(key).close()

    def close(self) -> None:
        for r in self._renderers.values():
            try:
                r.close()
            except Exception:  # a context made current in a thread that has ended
                pass
        self._renderers = {}

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def make_env(
    task: str,
    *,
    seed: int | None = None,
    clock: str = "frozen",
    visual_shift: str | None = None,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
    cameras: tuple[str, ...] = ("head", "side"),
    trajectory: str | None = None,
    instructions: str = "train",
    wrist_camera: bool = False,
) -> MovingTargetEnv:
    """Create the simulator of one task (see ``dwamlib.sim.TASKS``). ``trajectory``
    ``"domino-1|2|3"`` replaces the task's carrier path by a DOMINO-style one. ``visual_shift``
    names a style of ``scene.VISUAL_SHIFTS`` (the evaluation's shifts) or is ``"randomised"``:
    each episode's colours and lights drawn from its seed (``scene.random_style``)."""
    return MovingTargetEnv(
        task,
        seed=seed,
        clock=clock,
        visual_shift=visual_shift,
        image_size=image_size,
        cameras=cameras,
        trajectory=trajectory,
        instructions=instructions,
        wrist_camera=wrist_camera,
    )
