"""Demonstration steps as flat arrays for the reference policies.

Every step of every successful training episode is a sample: the robot state, the privileged
target state recorded with it (``MovingTargetEnv.privileged_state``), the task, the head image at
that step and ``frame_gap`` steps before (the first frame before the episode's start), and the
16-step chunk of commands from that step on (the last command repeated past the episode's end,
masked). Images are loaded only when a reference needs them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dwamlib.dataset import DemoDataset
from dwamlib.dataset.format import load_episode
from dwamlib.sim.tasks import TASKS

TASK_NAMES = tuple(TASKS)


@dataclass
class StepArrays:
    state: np.ndarray  # (N, 8) float32
    privileged: np.ndarray  # (N, 12) float32
    task: np.ndarray  # (N,) int64, index into TASK_NAMES
    action: np.ndarray  # (N, 8) float32, the command at each step
    episode_end: np.ndarray  # (N,) int64: index one past the episode's last step
    step: np.ndarray  # (N,) int64: the step within its episode
    images: np.ndarray | None  # (N, H, W, 3) uint8, the (first) camera's frames
    views: dict[str, np.ndarray] = field(default_factory=dict)  # every loaded camera's frames

    def __len__(self) -> int:
        return len(self.state)

    def chunks(self, idx: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Commands (B, horizon, 8) from each sample's step on, and their mask (B, horizon)."""
        steps = idx[:, None] + np.arange(horizon)[None]
        end = self.episode_end[idx][:, None]
        return self.action[np.minimum(steps, end - 1)], steps < end

    def episodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Each episode's first flat index and its length (in the order of the dataset's
        episodes, as ``DemoDataset.lengths()`` gives them)."""
        starts = np.flatnonzero(self.step == 0)
        return starts, np.diff(np.append(starts, len(self)))

    def earlier(self, idx: np.ndarray, gap: int) -> np.ndarray:
        """The sample index ``gap`` steps earlier in the same episode (its first step at most)."""
        return idx - np.minimum(self.step[idx], gap)


def load_steps(root, split: str = "train", camera: str | Sequence[str] | None = None) -> StepArrays:
    """The steps of a dataset's successful ``split`` episodes; ``camera`` (a name or several)
    also loads their frames (``images``: the first camera's, ``views``: each by name).
    Refuses episodes recorded without the privileged state."""
    cams = [camera] if isinstance(camera, str) else list(camera or ())
    ds = DemoDataset(root, split)
    if len(ds) == 0:
        raise ValueError(f"{root} has no successful {split} episodes")
    parts = {k: [] for k in ("state", "privileged", "task", "action", "end", "step")}
    frames = {c: [] for c in cams}
    n = 0
    for e in ds.entries:
        ep = load_episode(ds.root / "episodes" / f"{e['name']}.npz")
        if ep.privileged is None:
            raise ValueError(
                f"{e['name']} in {root} was recorded without the privileged target state that "
                "the reference policies learn from: collect the dataset again with this dwamlib"
            )
        t = len(ep)
        parts["state"].append(ep.state.astype(np.float32))
        parts["privileged"].append(ep.privileged.astype(np.float32))
        parts["task"].append(np.full(t, TASK_NAMES.index(ep.task)))
        parts["action"].append(ep.action.astype(np.float32))
        parts["end"].append(np.full(t, n + t))
        parts["step"].append(np.arange(t))
        for c in cams:
            if c not in ep.images:
                raise ValueError(f"{e['name']} has no {c!r} images ({list(ep.images)})")
            frames[c].append(ep.images[c])
        n += t
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    views = {c: np.concatenate(v) for c, v in frames.items()}
    return StepArrays(
        cat["state"],
        cat["privileged"],
        cat["task"].astype(np.int64),
        cat["action"],
        cat["end"].astype(np.int64),
        cat["step"].astype(np.int64),
        views[cams[0]] if cams else None,
        views,
    )
