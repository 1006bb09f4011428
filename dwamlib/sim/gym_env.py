"""The twelve moving-target tasks as gymnasium environments.

``import dwamlib`` registers one environment per task under the ``dwamlib/`` namespace
(``dwamlib.choices.GYM_IDS``: ``gymnasium.make("dwamlib/TTCube-v0")``; without importing
dwamlib first, ``gymnasium.make("dwamlib:dwamlib/TTCube-v0")``). Each wraps
``dwamlib.sim.MovingTargetEnv``, so a trial here is the evaluator's trial: the same seed gives the
same episode, the same success rule (the target lifted 3 cm for 0.5 s, the paper's Section 4.1
protocol) and the same 30 s limit.

Spaces follow the conventions of the gymnasium environments LeRobot evaluates on
(``lerobot.envs.utils.preprocess_observation`` turns them into ``observation.images.<camera>``,
``observation.state`` and ``observation.environment_state``):

- ``action``: ``Box(8,)``: 7 FR3 joint position targets (rad) within the Franka FCI limits
  (``dwamlib.fr3.Q_MIN`` / ``Q_MAX``) and the gripper command in [0, 1] (1 = open). Every step
  is one 20 Hz control period; the simulator moves each joint by at most its velocity limit per
  period (``dwamlib.fr3.clip_command``), as the real arm's safety layer does.
- ``observation`` (``obs_type``): ``"pixels_agent_pos"`` (default) gives ``pixels``, a dict of
  (H, W, 3) uint8 frames per camera, and ``agent_pos`` (8,): the joint positions and the gripper
  opening; ``"pixels_agent_pos_state"`` adds ``environment_state``, the simulator's privileged
  target state (``dwamlib.fr3.PRIVILEGED_FIELDS``, 12 values) that the oracle references read;
  ``"state"`` is ``agent_pos`` and ``environment_state`` without rendering.
- ``reward``: 1 on the step the episode succeeds, else 0 (the suite is scored by success);
  ``info`` carries ``is_success``, ``manipulation_score`` (the paper's MS), ``failure_reason``,
  ``task`` (the episode's instruction), ``seed`` and ``time``.
- ``terminated``: success, a collision or the target leaving the workspace; ``truncated``: the
  30 s limit.

``clock="realtime"`` lets the world run on while a policy thinks: ``env.unwrapped.advance(s)``
holds the arm's last command for ``s`` seconds of simulated time (the evaluator's latency
protocol) and returns the info of the episode afterwards.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from dwamlib.choices import GYM_EPISODE_STEPS
from dwamlib.fr3 import CONTROL_HZ, DEFAULT_IMAGE_SIZE, PRIVILEGED_FIELDS, Q_MAX, Q_MIN
from dwamlib.sim.env import EPISODE_SECONDS, StepInfo, make_env

OBS_TYPES = ("pixels_agent_pos", "pixels_agent_pos_state", "state")
EPISODE_STEPS = round(EPISODE_SECONDS * CONTROL_HZ)
if EPISODE_STEPS != GYM_EPISODE_STEPS:  # the registration's TimeLimit (dwamlib.register_envs)
    raise RuntimeError(f"dwamlib.choices.GYM_EPISODE_STEPS must be {EPISODE_STEPS}")
# measured joint positions may pass the FCI limits by MuJoCo's soft-constraint margin: the
# observation space allows this much beyond them (the action space allows nothing beyond)
STATE_TOLERANCE = 0.05  # rad


class MovingTargetGymEnv(gymnasium.Env):
    """One task of the suite behind gymnasium's API (see the module's docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str,
        *,
        obs_type: str = "pixels_agent_pos",
        render_mode: str | None = None,
        cameras: tuple[str, ...] = ("head", "side"),
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        clock: str = "frozen",
        visual_shift: str | None = None,
        instructions: str = "train",
        render_camera: str = "head",
        render_size: tuple[int, int] = (240, 320),
    ):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        cameras = tuple(cameras)
        if render_camera not in ("head", "side", "wrist"):
            raise ValueError(f"render_camera must be head, side or wrist, got {render_camera!r}")
        self.task, self.obs_type, self.render_mode = task, obs_type, render_mode
        self.render_camera, self.render_size = render_camera, tuple(render_size)
        self.sim = make_env(
            task,
            clock=clock,
            visual_shift=visual_shift,
            image_size=tuple(image_size),
            cameras=cameras,
            instructions=instructions,
            wrist_camera=render_camera == "wrist",
        )
        self.cameras = cameras
        low = np.concatenate([Q_MIN, [0.0]]).astype(np.float32)
        high = np.concatenate([Q_MAX, [1.0]]).astype(np.float32)
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        agent = spaces.Box(low - STATE_TOLERANCE, high + STATE_TOLERANCE, dtype=np.float32)
        parts: dict[str, spaces.Space] = {}
        if obs_type != "state":
            h, w = self.sim.image_size
            parts["pixels"] = spaces.Dict(
                {c: spaces.Box(0, 255, (h, w, 3), dtype=np.uint8) for c in cameras}
            )
        parts["agent_pos"] = agent
        if obs_type != "pixels_agent_pos":
            n = len(PRIVILEGED_FIELDS)
            parts["environment_state"] = spaces.Box(-np.inf, np.inf, (n,), dtype=np.float32)
        self.observation_space = spaces.Dict(parts)
        self._info: dict = {}

    # the task string LeRobot's evaluation looks for on an environment
    @property
    def task_description(self) -> str:
        return getattr(self.sim, "instruction", "")

    def _observation(self) -> dict:
        obs: dict = {}
        if self.obs_type != "state":
            obs["pixels"] = {c: self.sim.render(c) for c in self.cameras}
        obs["agent_pos"] = self.sim.state().astype(np.float32)
        if self.obs_type != "pixels_agent_pos":
            obs["environment_state"] = self.sim.privileged_state().astype(np.float32)
        return obs

    def _make_info(self, step: StepInfo | None) -> dict:
        sim = self.sim
        return {
            "is_success": bool(step.success) if step else False,
            "manipulation_score": float(sim.manipulation_score()),
            "failure_reason": step.failure_reason if step else None,
            "task": sim.instruction,
            "seed": int(sim._seed),
            "time": float(sim.time),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode. ``seed`` is the suite's episode seed (the evaluator's trial i of a
        task runs seed ``EVAL_SEED_OFFSET + i``); without one, the next is drawn from the
        environment's generator. ``options={"start_q": (7,)}`` starts the arm elsewhere than
        its home pose."""
        super().reset(seed=seed)
        options = dict(options or {})
        start_q = options.pop("start_q", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; the one option is start_q")
        episode = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.sim.reset(seed=int(episode), start_q=start_q)
        self._info = self._make_info(None)
        return self._observation(), dict(self._info)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape}: 7 joint targets (rad) and "
                f"the gripper command in [0, 1], got {a.shape}"
            )
        was = self._info.get("is_success", False)
        _, step = self.sim.step(a)
        info = self._make_info(step)
        self._info = info
        truncated = bool(step.done and not step.success and self.sim.time >= EPISODE_SECONDS - 1e-9)
        terminated = bool(step.done and not truncated)
        reward = 1.0 if step.success and not was else 0.0
        return self._observation(), reward, terminated, truncated, dict(info)

    def advance(self, seconds: float) -> dict:
        """Under ``clock="realtime"``: the world runs on for ``seconds`` while the arm holds its
        last command (a policy's inference time); the episode's info afterwards. Under the
        frozen clock nothing moves."""
        step = self.sim.advance(seconds)
        if step is not None:
            self._info = self._make_info(step)
        return dict(self._info)

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() was called without a render_mode; make the environment with "
                "render_mode='rgb_array'"
            )
            return None
        return self.sim.render(self.render_camera, size=self.render_size, pretty=True)

    def close(self):
        self.sim.close()


def lerobot_observation(obs: dict, info: dict) -> dict:
    """A gymnasium observation of this environment as LeRobot's evaluation hands it to a
    policy (``lerobot.envs.utils.preprocess_observation``): ``observation.images.<camera>``
    (1, 3, H, W) float32 in [0, 1], ``observation.state`` (1, 8), ``observation.environment_state``
    (1, 12) where observed, and ``task``: the episode's instruction, from ``info``."""

    out: dict = {}
    for camera, frame in obs.get("pixels", {}).items():
        image = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).float() / 255.0
        out[f"observation.images.{camera}"] = image[None]
    out["observation.state"] = torch.from_numpy(np.asarray(obs["agent_pos"], np.float32))[None]
    if "environment_state" in obs:
        env_state = np.asarray(obs["environment_state"], np.float32)
        out["observation.environment_state"] = torch.from_numpy(env_state)[None]
    out["task"] = [info["task"]]
    return out
