"""A LeRobot-shaped face for any dwamlib policy: ``reset``, ``select_action`` and
``predict_action_chunk`` on observation dicts keyed as LeRobot keys them.

LeRobot's policies (``PreTrainedPolicy``) are driven by a loop that hands them one observation
per control step, ``{"observation.images.<camera>": (1, 3, H, W) float in [0, 1],
"observation.state": (1, n), "task": [str]}`` (what ``lerobot.envs.utils.preprocess_observation``
makes of a gymnasium observation, and what a ``LeRobotDataset`` frame holds), and take back
``select_action``'s (1, A) action or ``predict_action_chunk``'s (1, H, A) chunk (float64 here:
the joint targets exactly as the evaluator executes them; ``.float()`` where float32 is wanted).
Real-time chunking there passes ``inference_delay`` and ``prev_chunk_left_over`` to
``predict_action_chunk``. ``LeRobotInterface`` gives a ``dwamlib.policy.Policy`` (or a reference
policy of ``dwamlib.baselines``) that face without importing lerobot: it owns the streaming motion
history (every observation's head frame is pushed at its ``timestamp``, or one control period
after the previous one), the start hold and the action queue, so that
``select_action`` in a gymnasium loop executes exactly what the evaluator's synchronous protocol
(``execution="sync"`` under the frozen clock) executes on the same seed.

Observations may also carry (H, W, 3) uint8 frames and unbatched vectors; torch tensors and numpy
arrays are both read. Only one environment at a time (batch size 1): the motion history belongs
to one episode.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch

from dwamlib.deploy.executor import hold_ticks
from dwamlib.fr3 import ACTION_DIM, CONTROL_DT
from dwamlib.rtc import RTCConfig, make_prefix

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGES = "observation.images"
TASK = "task"
TIMESTAMP = "timestamp"


def _array(value, key: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value)
    except Exception:
        raise TypeError(f"{key} must be an array or a tensor, got {type(value).__name__}") from None


def _unbatch(a: np.ndarray, key: str, ndim: int) -> np.ndarray:
    """``a`` without its batch dimension of one (it may have none)."""
    if a.ndim == ndim + 1:
        if a.shape[0] != 1:
            raise ValueError(
                f"{key} holds a batch of {a.shape[0]}; LeRobotInterface drives one environment "
                "(its motion history belongs to one episode): pass batches of one"
            )
        a = a[0]
    if a.ndim != ndim:
        raise ValueError(f"{key} must have {ndim} dimensions (or {ndim + 1} with a batch of one)")
    return a


def image_from_lerobot(value, key: str) -> np.ndarray:
    """(H, W, 3) uint8 from a LeRobot image (1, 3, H, W) / (3, H, W) float in [0, 1], or an
    (H, W, 3) uint8 frame. A uint8 frame divided by 255 in float32 comes back bit for bit."""
    a = _unbatch(_array(value, key), key, 3)
    if a.dtype == np.uint8:
        if a.shape[-1] != 3:
            raise ValueError(f"{key}: a uint8 frame must be (H, W, 3), got {a.shape}")
        return np.ascontiguousarray(a)
    if a.shape[0] != 3:
        raise ValueError(f"{key}: a float image must be channel first (3, H, W), got {a.shape}")
    a = a.astype(np.float32)
    if not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
        raise ValueError(f"{key}: a float image must lie in [0, 1] (LeRobot's convention)")
    return np.ascontiguousarray(np.round(a.transpose(1, 2, 0) * 255.0).astype(np.uint8))


def _vector(value, key: str, n: int) -> np.ndarray:
    a = _unbatch(_array(value, key), key, 1).astype(np.float64)
    if a.shape != (n,):
        raise ValueError(f"{key} must hold {n} values, got {a.shape[0]}")
    return a


def _task(value) -> str:
    if isinstance(value, (list, tuple)):
        if len(value) != 1:
            raise ValueError(f"{TASK} must name one task (a batch of one), got {len(value)}")
        value = value[0]
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{TASK} must be the instruction string, got {value!r}")
    return value


class LeRobotInterface:
    """``reset`` / ``select_action`` / ``predict_action_chunk`` around a dwamlib policy (see the
    module's docstring).

    ``select_action`` follows the synchronous protocol: it first holds the start pose for the
    policy's ``hold_start`` (gripper open) while the history fills, then queries a chunk whenever
    its queue is empty and returns the chunk's actions one per call. ``predict_action_chunk``
    is one query from this observation (it also feeds the history); with ``inference_delay``
    and ``prev_chunk_left_over`` (the old plan's actions from this observation on) the chunk is
    sampled with real-time chunking's guided inpainting (``rtc``: ``RTCConfig.for_execution
    ("rtc")`` for the policy's horizon by default). ``reset(seed)`` starts an episode; its seed
    seeds the sampler as the evaluator seeds a trial's.
    """

    def __init__(self, policy, *, rtc: RTCConfig | None = None, dt: float = CONTROL_DT):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a control period > 0 s, got {dt!r}")
        self.policy, self.dt = policy, dt
        self.rtc = rtc or RTCConfig.for_execution("rtc", horizon=policy.cfg.chunk)
        if self.rtc.horizon != policy.cfg.chunk:
            raise ValueError(
                f"rtc.horizon is {self.rtc.horizon}, the policy's chunk {policy.cfg.chunk}"
            )
        self.reset()

    # LeRobot's policies name their inputs in ``config.input_features``; these are ours
    @property
    def input_features(self) -> tuple[str, ...]:
        keys = [f"{OBS_IMAGES}.{c}" for c in self.policy.cameras] + [OBS_STATE, TASK]
        if getattr(self.policy, "needs_privileged", False):
            keys.append(OBS_ENV_STATE)
        return tuple(keys)

    def reset(self, seed: int | None = None) -> None:
        """A new episode: an empty motion history and action queue, the start hold anew."""
        self.history = self.policy.new_history()
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))
        self.queue: deque[np.ndarray] = deque()
        self._last_t: float | None = None
        self._frames = 0  # frames pushed this episode
        self._ticks = 0  # select_action calls this episode
        self._start: np.ndarray | None = None
        self._hold = hold_ticks(self.policy, self.dt)

    # ---------------------------------------------------------------------------------------
    def _read(self, obs: dict) -> tuple[dict, np.ndarray, str, dict]:
        if not isinstance(obs, dict):
            raise TypeError(f"an observation is a dict keyed as LeRobot keys it, got {type(obs)}")
        missing = [k for k in self.input_features if k not in obs]
        if missing:
            raise KeyError(
                f"the observation lacks {missing}; this policy reads {self.input_features}"
            )
        images = {
            c: image_from_lerobot(obs[f"{OBS_IMAGES}.{c}"], f"{OBS_IMAGES}.{c}")
            for c in self.policy.cameras
        }
        state = _vector(obs[OBS_STATE], OBS_STATE, ACTION_DIM)
        extra = {}
        if getattr(self.policy, "needs_privileged", False):
            env_state = _array(obs[OBS_ENV_STATE], OBS_ENV_STATE)
            extra["privileged"] = _unbatch(env_state, OBS_ENV_STATE, 1)
        return images, state, _task(obs[TASK]), extra

    def _observe(self, obs: dict, images: dict) -> None:
        """Push this observation's head frame into the history (once per timestamp)."""
        if TIMESTAMP in obs:
            t = float(_array(obs[TIMESTAMP], TIMESTAMP).reshape(-1)[0])
            if self._last_t is not None and t <= self._last_t:
                return  # the same frame again (a chunk asked for on an observation seen)
        else:  # one control period after the previous frame (k * dt, as the evaluator's clock)
            t = self._frames * self.dt
        camera = self.policy.camera
        self.history.push(None if camera is None else images[camera], t)
        self._last_t = t
        self._frames += 1

    def _query(self, images, state, task, extra, prefix=None) -> np.ndarray:
        kwargs = {} if prefix is None else {"prefix": prefix}
        chunk = self.policy.query(
            images,
            state,
            self.history.observation(),
            task,
            generator=self.generator,
            **kwargs,
            **extra,
        )
        return np.asarray(chunk, dtype=np.float64)

    @torch.no_grad()
    def predict_action_chunk(
        self, obs: dict, inference_delay: int | None = None, prev_chunk_left_over=None
    ) -> torch.Tensor:
        """(1, H, 8) joint targets and gripper commands from this observation."""
        images, state, task, extra = self._read(obs)
        self._observe(obs, images)
        prefix = None
        if prev_chunk_left_over is not None:
            prev = _array(prev_chunk_left_over, "prev_chunk_left_over").astype(np.float64)
            if prev.ndim == 3:
                prev = _unbatch(prev, "prev_chunk_left_over", 2)
            if prev.ndim != 2 or prev.shape[-1] != ACTION_DIM:
                raise ValueError(
                    f"prev_chunk_left_over must be (n, {ACTION_DIM}), got {prev.shape}"
                )
            if inference_delay is None:
                raise ValueError("prev_chunk_left_over needs inference_delay (control steps)")
            prefix = make_prefix(prev, int(inference_delay), self.rtc, "guided")
        chunk = self._query(images, state, task, extra, prefix)
        return torch.from_numpy(chunk)[None]

    @torch.no_grad()
    def select_action(self, obs: dict) -> torch.Tensor:
        """(1, 8): the action to execute now (see the class docstring)."""
        images, state, task, extra = self._read(obs)
        self._observe(obs, images)
        if self._start is None:
            self._start = state[:7].copy()
        self._ticks += 1
        if self._ticks <= self._hold:  # watching: the start pose held, gripper open
            action = np.concatenate([self._start, [1.0]])
        else:
            if not self.queue:
                self.queue.extend(self._query(images, state, task, extra))
            action = self.queue.popleft()
        return torch.from_numpy(np.asarray(action, np.float64))[None]
