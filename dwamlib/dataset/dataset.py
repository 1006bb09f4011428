"""Loading demonstrations, sampling training windows, and building batches.

``DemoDataset(root, split="train")`` reads a folder written by ``python -m dwamlib collect``.
``WindowSampler`` draws, each epoch, ``windows_per_episode`` chunk boundaries from every episode
without replacement (paper appendix: 10 windows per episode per epoch), optionally sharded across
data-parallel ranks. ``make_batch`` assembles the model inputs at those boundaries: the current
images, the flow history with its descriptors and masks, the state, the 16-step action chunk and
the future frames that the video expert predicts.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dwamlib.dataset.format import VIEWS_DIR, Episode, load_episode, load_views
from dwamlib.model.config import LEVER_COMMIT
from dwamlib.motion import DescriptorStats, EpisodeMotion, MotionConfig, past_frames
from dwamlib.utils.checks import check_name


@dataclass(frozen=True)
class BatchConfig:
    chunk: int = 16  # H: actions per chunk
    future_frames: int = 4  # future frames of the cameras for the video target
    future_stride: int = 4  # policy steps between future frames
    cameras: tuple[str, ...] = ("head",)  # the views handed to the model (ModelConfig.views)

    def __post_init__(self) -> None:
        for name in ("chunk", "future_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"BatchConfig.{name}={v!r} must be an integer >= 1")
        if not isinstance(self.future_frames, int) or self.future_frames < 0:
            raise ValueError(f"BatchConfig.future_frames={self.future_frames!r} must be >= 0")


class DemoDataset:
    """Episodes of one split, loaded lazily with a small cache."""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        successes_only: bool = True,
        tasks: list[str] | None = None,
        cache_size: int = 64,
    ):
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.exists():
            raise FileNotFoundError(
                f"{mpath} not found: is {self.root} a dwamlib dataset? "
                "Create one with `python -m dwamlib collect`."
            )
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{mpath} is not valid JSON ({e}): recollect the dataset") from None
        missing = [k for k in ("motion", "flow_camera", "episodes") if k not in self.manifest]
        if missing:
            raise ValueError(
                f"{mpath} is not a dataset manifest: it lacks {missing} (written by "
                "`python -m dwamlib collect`?)"
            )
        if split not in ("train", "validation", "all"):
            raise ValueError(f"split must be 'train', 'validation' or 'all', got {split!r}")
        self.split = split
        self.motion_cfg = MotionConfig.from_dict(self.manifest["motion"])
        self.flow_camera = self.manifest["flow_camera"]
        entries = self.manifest["episodes"]
        need = ("name", "task", "split", "success", "steps")
        if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
            raise ValueError(f"{mpath}: 'episodes' must be a list of entries (objects)")
        for i, e in enumerate(entries):
            lack = [k for k in need if k not in e]
            if lack:
                raise ValueError(
                    f"{mpath}: episode entry {i} ({e.get('name', '?')}) lacks {lack}: recollect "
                    "the dataset"
                )
            check_name(e["name"], f"{mpath}: episode entry {i}'s name")
            if e.get("relabelled") or e.get("train_from"):  # the lever study's DAgger, recovery
                raise ValueError(
                    f"{mpath}: episode {e['name']} is a relabelled rollout or a recovery "
                    f"demonstration, retired levers (docs/levers.md): read it at commit "
                    f"{LEVER_COMMIT}"
                )
        self.entries = [
            e
            for e in entries
            if (split == "all" or e["split"] == split)
            and (e["success"] or not successes_only)
            and (tasks is None or e["task"] in tasks)
        ]
        stats_path = self.root / "descriptor_stats.json"
        self.descriptor_stats = DescriptorStats.load(stats_path) if stats_path.exists() else None
        self._cache: OrderedDict[int, tuple[Episode, EpisodeMotion]] = OrderedDict()
        self._cache_size = cache_size

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> tuple[Episode, EpisodeMotion]:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        name = self.entries[i]["name"]
        ep = load_episode(self.root / "episodes" / f"{name}.npz")
        added = self.root / VIEWS_DIR / f"{name}.npz"  # cameras added later (add_cameras)
        if added.exists():
            ep = replace(ep, images={**ep.images, **load_views(added, len(ep))})
        em = EpisodeMotion.load(self.root / "motion" / f"{name}.npz", self.motion_cfg)
        if len(em) != len(ep):
            raise ValueError(f"{name}: motion has {len(em)} steps, the episode {len(ep)}")
        self._cache[i] = (ep, em)
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return ep, em

    def lengths(self) -> np.ndarray:
        return np.array([e["steps"] for e in self.entries])

    def fingerprint(self) -> str:
        """A short hash of what training reads (stored with checkpoints, checked on resume): the
        motion configuration, the flow camera and the content of every episode and motion file
        of this split, so the same names with other frames, or the same episodes under another
        motion configuration, are another dataset. Computed once per instance."""
        if getattr(self, "_fingerprint", None) is None:
            self._digest()
        return self._fingerprint

    def episode_digests(self) -> list[str]:
        """Per episode, a short hash of what training reads of it (its name, length and
        outcome, its episode and motion files, the motion configuration and the flow camera):
        the same digest in two datasets is the same episode, e.g. a demonstration that a merged
        dataset links in, so latents encoded for one serve the other
        (``LatentBatcher(cache_dir=...)``). Computed once per instance, with ``fingerprint``."""
        if getattr(self, "_episode_digests", None) is None:
            self._digest()
        return list(self._episode_digests)

    def _digest(self) -> None:
        setting = json.dumps([self.manifest["motion"], self.flow_camera]).encode()
        h = hashlib.sha256()
        h.update(setting)
        digests = []
        for e in self.entries:
            head = f"{e['name']}:{e['steps']}:{e['success']};".encode()
            h.update(head)
            one = hashlib.sha256(setting + head)
            for sub in ("episodes", "motion"):
                with open(self.root / sub / f"{e['name']}.npz", "rb") as f:
                    d = hashlib.file_digest(f, "sha256").digest()
                h.update(d)
                one.update(d)
            digests.append(one.hexdigest()[:16])
        self._fingerprint, self._episode_digests = h.hexdigest()[:16], digests


class WindowSampler:
    """Per epoch, ``windows_per_episode`` distinct chunk boundaries from every episode.

    Iterating yields (episode index, step) pairs in a shuffled order; with ``world_size`` > 1 each
    rank gets a disjoint, equally long share of the epoch. ``resample=False`` draws the windows
    once and only reshuffles them every epoch: a run then sees ``windows_per_episode`` windows of
    each episode in all, so a cache of their latents stays bounded (and, after the first epoch,
    complete) however long the run is. ``first_step`` > 0 draws the boundaries from that step
    of each episode on (the last step where an episode is shorter), e.g. past a start hold in
    which a policy that watches first never queries; an array gives each episode its own.
    """

    def __init__(
        self,
        lengths: np.ndarray,
        windows_per_episode: int = 10,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        resample: bool = True,
        first_step: int | np.ndarray = 0,
    ):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world_size {world_size}")
        self.lengths = np.asarray(lengths, int)
        first = np.broadcast_to(np.asarray(first_step, int), self.lengths.shape)
        if (first < 0).any():
            raise ValueError(f"first_step must be >= 0, got {first_step}")
        self._first = first
        self.k, self.seed, self.rank, self.world_size = windows_per_episode, seed, rank, world_size
        self.resample = resample
        self.epoch = 0  # the epoch that iterating the sampler yields

    def _span(self, i: int) -> tuple[int, int]:
        """The first step and the number of steps windows of episode ``i`` start at."""
        n = int(self.lengths[i])
        lo = min(int(self._first[i]), n - 1)
        return lo, n - lo

    def _rank_share(self, items: list) -> list:
        """This rank's equally long share of ``items`` (the remainder is dropped)."""
        per_rank = len(items) // self.world_size
        return items[self.rank * per_rank : (self.rank + 1) * per_rank]

    def every_step(self, stride: int = 1) -> list[tuple[int, int]]:
        """Every boundary windows may start at, in every episode, ``stride`` steps apart
        (episode order; this rank's share as ``epoch_items``), e.g. all the demonstrated states
        for a learner that needs no latents of them (``dwamlib.train.estimator.from_batcher``)."""
        if not (isinstance(stride, int) and stride >= 1):
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        items = []
        for i in range(len(self.lengths)):
            lo, m = self._span(i)
            items.extend((i, s) for s in range(lo, lo + m, stride))
        return self._rank_share(items)

    def epoch_items(self, epoch: int | None = None) -> list[tuple[int, int]]:
        epoch = self.epoch if epoch is None else epoch
        rng = np.random.default_rng([self.seed, epoch if self.resample else 0])
        items = []
        for i in range(len(self.lengths)):
            lo, m = self._span(i)
            steps = lo + rng.choice(m, size=min(self.k, m), replace=False)
            items.extend((i, int(s)) for s in steps)
        if not self.resample:  # the same windows, a new order
            rng = np.random.default_rng([self.seed, epoch, 1])
        order = rng.permutation(len(items))
        items = [items[j] for j in order]
        return self._rank_share(items)

    def __iter__(self):
        return iter(self.epoch_items())

    def __len__(self) -> int:
        spans = np.array([self._span(i)[1] for i in range(len(self.lengths))], int)
        return int(np.minimum(spans, self.k).sum()) // self.world_size


def make_batch(
    dataset: DemoDataset, items: list[tuple[int, int]], cfg: BatchConfig = BatchConfig()
) -> dict[str, np.ndarray]:
    """Model inputs at the given (episode, step) boundaries, as numpy arrays.

    Keys (B = len(items), V = cameras, K = history intervals, F = future frames):
        images (B, V, H, W, 3) uint8       current frames
        flow_rgb (B, K, h, w, 3) uint8     history-flow renderings R_1..R_K
        past_rgb (B, K, H, W, 3) uint8     flow-camera frames at the intervals' starts (black
                                           before the episode's first frame)
        features (B, K, 12) float32        raw descriptors
        features_std (B, K, 12) float32    standardised with the dataset's statistics (if fitted)
        interval_valid, acceleration_valid (B, K) bool
        state (B, 8) float32
        actions (B, H, 8) float32          the chunk a_t..a_{t+H-1}, the last action repeated
        action_mask (B, H) bool            False where the chunk ran past the episode's end
        future (B, F, V, H, W, 3) uint8    the cameras' frames at t + stride, ..., t + F stride
        instruction, task: lists of str; episode, step: (B,) int64
    """
    out: dict[str, list] = {
        k: []
        for k in (
            "images",
            "flow_rgb",
            "past_rgb",
            "features",
            "interval_valid",
            "acceleration_valid",
            "state",
            "actions",
            "action_mask",
            "future",
            "instruction",
            "task",
            "episode",
            "step",
        )
    }
    for i, t in items:
        ep, em = dataset[i]
        n = len(ep)
        if not 0 <= t < n:
            raise IndexError(f"step {t} outside episode {i} of {n} steps")
        obs = em.observation(t)
        out["images"].append(np.stack([ep.images[c][t] for c in cfg.cameras]))
        out["flow_rgb"].append(obs.flow_rgb)
        cam = ep.images[dataset.flow_camera]
        out["past_rgb"].append(past_frames(cam.__getitem__, obs.intervals[:, 0], cam.shape[1:]))
        out["features"].append(obs.features)
        out["interval_valid"].append(obs.interval_valid)
        out["acceleration_valid"].append(obs.acceleration_valid)
        out["state"].append(ep.state[t])
        idx = np.arange(t, t + cfg.chunk)
        out["actions"].append(ep.action[np.minimum(idx, n - 1)])
        out["action_mask"].append(idx < n)
        fut = np.minimum(t + cfg.future_stride * np.arange(1, cfg.future_frames + 1), n - 1)
        out["future"].append(np.stack([ep.images[c][fut] for c in cfg.cameras], axis=1))
        out["instruction"].append(ep.instruction)
        out["task"].append(ep.task)
        out["episode"].append(i)
        out["step"].append(t)
    batch = {k: (v if k in ("instruction", "task") else np.stack(v)) for k, v in out.items()}
    if dataset.descriptor_stats is not None:
        batch["features_std"] = dataset.descriptor_stats.standardise(
            batch["features"], batch["interval_valid"], batch["acceleration_valid"]
        )
    return batch
