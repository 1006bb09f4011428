"""The on-disk demonstration format.

A dataset folder holds:

    manifest.json                 format version, cameras, image size, motion config, episodes
    episodes/<task>_s<seed>.npz   one episode, written atomically
    motion/<task>_s<seed>.npz     its precomputed history flow (``dwamlib.motion.EpisodeMotion``)
    descriptor_stats.json         descriptor statistics fitted on the training split

An episode file is a numpy ``.npz`` (no pickle) with, for T control steps at 20 Hz:

    image_<camera>   (T, H, W, 3) uint8   what the camera saw before the action
    state            (T, 8) float32       7 joint positions (rad) + gripper opening in [0, 1]
    action           (T, 8) float32       the command sent at that step
    time             (T,) float64         physical simulator time in seconds
    qpos             (T, nq) float64      the full simulator state, for 3D replay
    privileged       (T, 12) float32      the true target state (``MovingTargetEnv.
                                          privileged_state``), for the reference policies;
                                          absent in episodes recorded before it existed
    meta             JSON string          task, level, seed, instruction, success, failure reason,
                                          manipulation score, the episode parameters

Episodes are split into training and validation by seed pair (seeds 2k and 2k + 1 stay together,
so an ambiguous pair is never split): pair k is in validation when k % 10 == 9.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dwamlib.utils.io import atomic_write_bytes

FORMAT_VERSION = 1


@dataclass
class Episode:
    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    time: np.ndarray
    qpos: np.ndarray
    meta: dict = field(default_factory=dict)
    privileged: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.time)

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def success(self) -> bool:
        return bool(self.meta.get("success", False))

    @property
    def instruction(self) -> str:
        return self.meta["instruction"]

    def validate(self) -> None:
        if not isinstance(self.meta, dict):
            raise ValueError(
                f"episode meta must be a dict (task, seed, instruction, ...), got "
                f"{type(self.meta).__name__}"
            )
        t = len(self.time)
        for name, arr, shape in (("state", self.state, (t, 8)), ("action", self.action, (t, 8))):
            if arr.shape != shape:
                raise ValueError(f"episode {name} has shape {arr.shape}, expected {shape}")
        for cam, im in self.images.items():
            if im.dtype != np.uint8 or im.ndim != 4 or im.shape[0] != t or im.shape[3] != 3:
                raise ValueError(
                    f"episode image_{cam} must be (T, H, W, 3) uint8, got {im.shape} {im.dtype}"
                )
        if self.qpos.shape[0] != t:
            raise ValueError(f"episode qpos has {self.qpos.shape[0]} rows, expected {t}")
        if self.privileged is not None and self.privileged.shape[0] != t:
            raise ValueError(
                f"episode privileged has {self.privileged.shape[0]} rows, expected {t}"
            )
        for name, arr in (("state", self.state), ("action", self.action), ("time", self.time)):
            bad = ~np.isfinite(np.asarray(arr, dtype=np.float64))
            if bad.any():
                rows = np.flatnonzero(bad.reshape(len(arr), -1).any(axis=1))
                raise ValueError(
                    f"episode {name} has non-finite values at {len(rows)} steps (first: step "
                    f"{rows[0]}); a policy trained on it would be non-finite"
                )
        if t and (np.diff(self.time) < 0).any():
            raise ValueError("episode timestamps go backwards")
        if t > 1 and np.diff(self.time).max() > 10.0:
            raise ValueError(
                f"episode timestamps jump by {np.diff(self.time).max():.3g} between steps: "
                "time must be in seconds (not ms or ns)"
            )


def episode_name(task: str, seed: int) -> str:
    return f"{task}_s{int(seed):06d}"


def split_of(seed: int) -> str:
    """'train' or 'validation', by seed pair (an ambiguous pair is never split)."""
    return "validation" if (int(seed) // 2) % 10 == 9 else "train"


def save_episode(path: str | os.PathLike, ep: Episode) -> Path:
    """Write an episode atomically (a crash never leaves a half-written file)."""
    ep.validate()
    arrays = {f"image_{c}": im for c, im in ep.images.items()}
    arrays.update(
        state=ep.state.astype(np.float32),
        action=ep.action.astype(np.float32),
        time=ep.time.astype(np.float64),
        qpos=ep.qpos.astype(np.float64),
        meta=np.array(json.dumps(ep.meta, sort_keys=True)),
        format_version=np.array(FORMAT_VERSION),
    )
    if ep.privileged is not None:
        arrays["privileged"] = ep.privileged.astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def load_episode(path: str | os.PathLike) -> Episode:
    """Read an episode file; a truncated or foreign file raises ``ValueError`` naming it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise ValueError(
                    f"{path}: episode format {version}, this dwamlib reads {FORMAT_VERSION}"
                )
            images = {k[len("image_") :]: z[k] for k in z.files if k.startswith("image_")}
            ep = Episode(
                images,
                z["state"],
                z["action"],
                z["time"],
                z["qpos"],
                json.loads(str(z["meta"])),
                z["privileged"] if "privileged" in z.files else None,
            )
    except FileNotFoundError:
        raise FileNotFoundError(f"episode file not found: {path}") from None
    except (zipfile.BadZipFile, zlib.error, KeyError, EOFError, OSError) as e:
        raise ValueError(
            f"{path} is not a readable dwamlib episode ({type(e).__name__}: {e}); delete it and "
            "rerun `python -m dwamlib collect` with the same --out to record it again"
        ) from None
    except (json.JSONDecodeError, ValueError) as e:
        raise ValueError(f"{path} is not a readable dwamlib episode: {e}") from None
    try:
        ep.validate()
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return ep


# a dataset's added cameras (``rerender.add_cameras``): one file per episode in this folder,
# the frames under the episode file's own keys (``image_<camera>``)
VIEWS_DIR = "views"


def save_views(path: str | os.PathLike, images: dict[str, np.ndarray]) -> Path:
    """Write the frames of cameras added to an episode (camera -> (T, H, W, 3) uint8)
    atomically, under the keys ``save_episode`` gives them."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{f"image_{c}": im for c, im in images.items()})
    return atomic_write_bytes(path, buf.getvalue())


def load_views(path: str | os.PathLike, steps: int) -> dict[str, np.ndarray]:
    """The added cameras' frames of an episode of ``steps`` steps (``save_views``); frames of
    another length raise ``ValueError`` naming the file."""
    with np.load(path, allow_pickle=False) as z:
        views = {k[len("image_") :]: z[k] for k in z.files if k.startswith("image_")}
    if any(len(v) != steps for v in views.values()):
        raise ValueError(f"{path}: its frames do not match the episode's {steps} steps")
    return views


def is_complete(path: str | os.PathLike) -> bool:
    """True when ``path`` is a whole, valid episode: every array decompresses (its CRC checks)
    and validates. A damaged file is not complete, so a resumed collection records it again."""
    try:
        load_episode(path)
        return True
    except (ValueError, FileNotFoundError):
        return False
