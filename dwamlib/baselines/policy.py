"""``ReferencePolicy``: a reference behind the runtime's policy interface.

The runtime (``dwamlib.deploy.simulate_execution``) and the evaluator drive every policy the same
way: ``new_history()`` and ``history.push(frame, t)`` at every tick, and
``query(images, state, motion, instruction, ...)`` when a chunk is due. A reference keeps the
frames it needs in a ``FrameHistory`` (the image reference) or none (the state references) and
reads the simulator's privileged target state where the runtime passes it (``privileged=``;
``needs_privileged`` says so). References are deterministic regressors: under real-time chunking
they ignore the old plan (their chunk joins it as a naive switch at the delay).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from dwamlib.baselines.data import TASK_NAMES
from dwamlib.baselines.nets import ChunkMLP, KeypointEncoder
from dwamlib.fr3 import DEFAULT_IMAGE_SIZE, PRIVILEGED_FIELDS
from dwamlib.model.checkpoint import load_checkpoint, load_state_strict, save_checkpoint
from dwamlib.model.inputs import Normalizer
from dwamlib.policy import StartHold
from dwamlib.sim.tasks import task_of_instruction

KIND = "dwamlib-reference"
VELOCITY_FIELDS = ("target_vx", "target_vy", "target_vz", "carrier_yaw_rate")
YAW_FIELDS = ("target_yaw_sin", "target_yaw_cos", "carrier_yaw_rate")


@dataclass(frozen=True)
class ReferenceConfig:
    """What a reference reads and how large it is."""

    name: str
    inputs: str  # "state" (privileged) or "image"
    privileged: tuple[str, ...] = ()  # the PRIVILEGED_FIELDS it reads
    camera: str | None = None
    frame_gap: int = 4  # image: the earlier frame is this many steps back
    chunk: int = 16
    action_size: int = 8
    width: int = 512
    depth: int = 3
    keypoints: int = 32

    @property
    def privileged_index(self) -> list[int]:
        return [PRIVILEGED_FIELDS.index(f) for f in self.privileged]

    def features(self) -> int:
        """The MLP's input width."""
        base = 8 + len(TASK_NAMES)
        return base + (len(self.privileged) if self.inputs == "state" else 2 * self.keypoints)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ReferenceConfig:
        return cls(**{**d, "privileged": tuple(d["privileged"])})


class ReferenceNet(torch.nn.Module):
    """Features (state, task, privileged state or image keypoints) -> a normalised chunk."""

    def __init__(self, cfg: ReferenceConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = KeypointEncoder(2, cfg.keypoints) if cfg.inputs == "image" else None
        self.head = ChunkMLP(cfg.features(), cfg.chunk, cfg.action_size, cfg.width, cfg.depth)

    def forward(self, vector: torch.Tensor, frames: torch.Tensor | None = None) -> torch.Tensor:
        """vector (B, 8 + tasks [+ privileged]); frames (B, 2, 3, H, W) in [0, 1] (image)."""
        if self.encoder is not None:
            vector = torch.cat([vector, self.encoder(frames)], dim=1)
        return self.head(vector)


def task_one_hot(task: np.ndarray) -> np.ndarray:
    out = np.zeros((len(task), len(TASK_NAMES)), np.float32)
    out[np.arange(len(task)), task] = 1.0
    return out


def frames_tensor(frames: np.ndarray) -> torch.Tensor:
    """(B, F, H, W, 3) uint8 -> (B, F, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 1, 4, 2, 3).float() / 255.0


class NoHistory:
    """The history of a policy that reads no frames."""

    def push(self, frame, t) -> None:
        return None

    def observation(self):
        return None


@dataclass
class FrameHistory:
    """The last ``gap + 1`` frames; ``observation()`` = (frame gap steps back, current)."""

    gap: int
    frames: deque = field(default_factory=deque)

    def push(self, frame: np.ndarray, t: float) -> None:
        self.frames.append(np.asarray(frame))
        while len(self.frames) > self.gap + 1:
            self.frames.popleft()

    def observation(self) -> np.ndarray:
        if not self.frames:
            raise RuntimeError("FrameHistory: push a frame before asking for an observation")
        return np.stack([self.frames[0], self.frames[-1]])  # (2, H, W, 3)


class ReferencePolicy(StartHold):
    def __init__(
        self,
        net: ReferenceNet,
        state_norm: Normalizer,
        action_norm: Normalizer,
        privileged_norm: Normalizer | None = None,
        meta: dict | None = None,
    ):
        self.net = net.eval()
        self.cfg = net.cfg
        self.state_norm, self.action_norm = state_norm, action_norm
        self.privileged_norm = privileged_norm
        self.camera = self.cfg.camera
        self.cameras = () if self.camera is None else (self.camera,)
        self.image_size = DEFAULT_IMAGE_SIZE  # the cameras' frames (bc_image reads them)
        self.needs_privileged = self.cfg.inputs == "state"
        self.guided_sampling = False  # no sampler to guide: RTC joins its chunk naively
        self.meta = meta or {}
        self.source: str | None = None

    def new_history(self):
        return FrameHistory(self.cfg.frame_gap) if self.camera else NoHistory()

    def features(self, state: np.ndarray, task: np.ndarray, privileged=None) -> np.ndarray:
        """The MLP's vector inputs (B, D) from raw states (B, 8), task indices (B,) and the
        privileged states (B, 12)."""
        parts = [self.state_norm.normalise(state), task_one_hot(task)]
        if self.cfg.inputs == "state":
            if privileged is None:
                raise ValueError(
                    f"the {self.cfg.name!r} reference reads the simulator's privileged target "
                    "state: run it through dwamlib's evaluator or pass privileged="
                )
            p = np.asarray(privileged, np.float32)[:, self.cfg.privileged_index]
            parts.append(self.privileged_norm.normalise(p))
        return np.concatenate(parts, axis=1).astype(np.float32)

    @torch.no_grad()
    def query(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        motion,
        instruction: str,
        *,
        privileged: np.ndarray | None = None,
        **_sampling,
    ) -> np.ndarray:
        """Actions (H, 8) in robot units. ``motion`` is this policy's history observation (the
        two frames of the image reference). The instruction is read as its task (a one-hot:
        the suite's 72 instructions name 12 tasks, none twice). Sampling options (prefix,
        generator, ...) do not apply to a deterministic regressor and are ignored."""
        vec = self.features(
            np.asarray(state, np.float32)[None],
            np.array([TASK_NAMES.index(task_of_instruction(instruction))]),
            None if privileged is None else np.asarray(privileged)[None],
        )
        frames = None if self.camera is None else frames_tensor(np.asarray(motion)[None])
        a = self.net(torch.from_numpy(vec), frames)[0].numpy()
        return self.action_norm.denormalise(a)

    # ----------------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike, extra_meta: dict | None = None) -> Path:
        meta = dict(
            kind=KIND,
            reference=self.cfg.to_dict(),
            state_norm=self.state_norm.to_dict(),
            action_norm=self.action_norm.to_dict(),
            privileged_norm=None
            if self.privileged_norm is None
            else self.privileged_norm.to_dict(),
            **{**self.meta, **(extra_meta or {})},
        )
        return save_checkpoint(
            folder, {f"net.{k}": v for k, v in self.net.state_dict().items()}, meta
        )

    @classmethod
    def load(cls, folder: str | os.PathLike) -> ReferencePolicy:
        tensors, meta = load_checkpoint(folder)
        if meta.get("kind") != KIND:
            raise ValueError(f"{folder} is not a reference policy (kind {meta.get('kind')!r})")
        cfg = ReferenceConfig.from_dict(meta["reference"])
        net = ReferenceNet(cfg)
        load_state_strict(net, tensors, "net.", str(folder))
        pn = meta.get("privileged_norm")
        skip = ("kind", "reference", "state_norm", "action_norm", "privileged_norm")
        policy = cls(
            net,
            Normalizer.from_dict(meta["state_norm"]),
            Normalizer.from_dict(meta["action_norm"]),
            None if pn is None else Normalizer.from_dict(pn),
            {k: v for k, v in meta.items() if k not in skip + ("weights_sha256", "meta_sha256")},
        )
        policy.source = str(folder)
        return policy
