"""Training batches from a demonstration dataset, deterministic in the global step.

``ItemStream`` lays the epochs of a ``WindowSampler`` end to end, so global step k always reads
the same B windows; each process takes its slice of them. ``LatentBatcher`` turns windows into
model inputs with the frozen VAE and the text encoder, caching the latents of every window it has
encoded (the VAE is frozen, so they never change) in a ``LatentStore``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save
from tqdm.auto import tqdm

from dwamlib.dataset import BatchConfig, DemoDataset, WindowSampler, make_batch
from dwamlib.fr3 import relative_target
from dwamlib.model.config import ModelConfig
from dwamlib.model.inputs import Normalizer, ObservationEncoder, future_video
from dwamlib.model.text import TextEncoder
from dwamlib.policy import Policy
from dwamlib.train.state import state_digest
from dwamlib.utils.io import atomic_write_bytes


class ItemStream:
    def __init__(self, sampler: WindowSampler):
        self.sampler = sampler
        self.per_epoch = len(sampler.epoch_items(0))
        if self.per_epoch == 0:
            raise ValueError("the dataset has no windows to sample")
        self._cache: dict[int, list] = {}

    def _epoch(self, e: int) -> list:
        if e not in self._cache:
            self._cache = {e: self.sampler.epoch_items(e)}
        return self._cache[e]

    def global_items(self, step: int, batch: int) -> list[tuple[int, int]]:
        out = []
        for i in range(step * batch, (step + 1) * batch):
            out.append(self._epoch(i // self.per_epoch)[i % self.per_epoch])
        return out


def local_slice(n: int, rank: int, world: int) -> slice:
    if n % world:
        raise ValueError(f"the global batch {n} does not split over {world} processes")
    per = n // world
    return slice(rank * per, (rank + 1) * per)


class LatentStore:
    """Latents keyed by window, copied into large preallocated blocks.

    Keeping thousands of small long-lived tensors (8 KB each for the tiny preset) between the
    VAE's large temporaries fragments the C heap: a full tiny run grew by ~200 KB of resident
    memory per cached window. Here every shape gets blocks of ``block`` slots, allocated once,
    so the cache costs what its latents weigh.
    """

    def __init__(self, block: int = 1024):
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.block = block
        self._index: dict[tuple, tuple[tuple, int]] = {}
        self._blocks: dict[tuple, list[torch.Tensor]] = {}
        self._used: dict[tuple, int] = {}

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key: tuple) -> bool:
        return key in self._index

    def keys(self) -> list[tuple]:
        """The stored keys, in the order they were stored."""
        return list(self._index)

    def _slot(self, shape: tuple, n: int) -> torch.Tensor:
        return self._blocks[shape][n // self.block][n % self.block]

    def get(self, key: tuple) -> torch.Tensor:
        shape, n = self._index[key]
        return self._slot(shape, n)

    def put(self, key: tuple, z: torch.Tensor) -> torch.Tensor:
        """Store a copy of ``z`` (any shape, float) under ``key``; returns the stored view."""
        if key in self._index:
            raise KeyError(f"{key} is already stored")
        shape = (tuple(z.shape), z.dtype)
        n = self._used.get(shape, 0)
        blocks = self._blocks.setdefault(shape, [])
        if n // self.block == len(blocks):
            blocks.append(torch.empty((self.block, *z.shape), dtype=z.dtype))
        slot = self._slot(shape, n)
        slot.copy_(z)
        self._used[shape] = n + 1
        self._index[key] = (shape, n)
        return slot

    def nbytes(self) -> int:
        """Bytes allocated by the blocks (used and free slots)."""
        return sum(b.nbytes for blocks in self._blocks.values() for b in blocks)

    def save(self, path: str | Path, meta: dict | None = None) -> Path:
        """Every stored latent in one safetensors file (written atomically), its keys and
        ``meta`` in the header."""

        tensors, index = {}, []
        for g, (shape, blocks) in enumerate(self._blocks.items()):
            n = self._used[shape]
            tensors[f"group{g}"] = torch.cat(blocks)[:n].contiguous()
            index.append([])
        slots = {shape: g for g, shape in enumerate(self._blocks)}
        for key, (shape, n) in self._index.items():
            index[slots[shape]].append([list(key), n])
        header = {"index": json.dumps(index), "meta": json.dumps(meta or {})}
        return atomic_write_bytes(path, save(tensors, metadata=header))

    @classmethod
    def load(cls, path: str | Path, block: int = 1024) -> tuple[LatentStore, dict]:
        """The store ``save`` wrote and its ``meta``."""
        store = cls(block)
        return store, store.read(path)

    def read(self, path: str | Path, rename=None) -> dict:
        """Add the latents of the file ``save`` wrote to this store; returns its ``meta``.
        ``rename(key)``: the key to store a latent under, or None to leave it out (default:
        every latent under its own key; keys already stored are left as they are)."""

        try:
            f = safe_open(str(path), framework="pt")
        except Exception as e:  # safetensors raises its own error types for a damaged file
            raise ValueError(f"{path} is not a readable latent cache: {e}") from e
        with f:
            header = f.metadata() or {}
            if "index" not in header:
                raise ValueError(f"{path} is not a latent cache (no index in its header)")
            for g, entries in enumerate(json.loads(header["index"])):
                keys = [(_key(k) if rename is None else rename(_key(k)), n) for k, n in entries]
                keys = [(k, n) for k, n in keys if k is not None and k not in self]
                if not keys:
                    continue
                group = f.get_tensor(f"group{g}")
                for key, n in keys:
                    self.put(key, group[n])
        return json.loads(header.get("meta", "{}"))

    @staticmethod
    def read_meta(path: str | Path) -> dict | None:
        """The ``meta`` of a file ``save`` wrote, without its latents (None: not a cache)."""

        try:
            with safe_open(str(path), framework="pt") as f:
                header = f.metadata() or {}
        except Exception:
            return None
        return json.loads(header["meta"]) if "index" in header and "meta" in header else None


def _key(key: list) -> tuple:
    return tuple(k if isinstance(k, str) else int(k) for k in key)


def _episode_slot(key: tuple) -> int:
    """Where a ``LatentBatcher`` key names its episode: ("cond", kind, episode, t) or
    ("future", episode, t)."""
    return 2 if key[0] == "cond" else 1


def target_state(entry: dict, privileged: np.ndarray | None) -> np.ndarray:
    """(T, 6) the target relative to the grip point (m) and its velocity (m/s) of an episode
    (its manifest ``entry``), from its recorded ``MovingTargetEnv.privileged_state``
    (``ESTIMATE_FIELDS``)."""
    if privileged is None:
        raise ValueError(
            f"the episode {entry['name']} was recorded without the privileged state the "
            "auxiliary target head learns from: collect the dataset again with this dwamlib (an "
            "imported LeRobot dataset needs observation.environment_state, the 12 values of "
            "dwamlib.fr3.PRIVILEGED_FIELDS), or train without the target estimator "
            "(`train --data`)"
        )
    return relative_target(privileged)


def check_views(dataset: DemoDataset, cfg: ModelConfig) -> None:
    """Refuse a camera layout the dataset cannot feed: a view it did not record, or a head view
    other than the camera its history flow was rendered from."""
    recorded = list(dataset.manifest.get("cameras", []))
    missing = [c for c in cfg.views if c not in recorded]
    if missing:
        cams = ",".join(dict.fromkeys(recorded + missing))
        raise ValueError(
            f"{dataset.root} recorded the cameras {recorded}; the layout {list(cfg.views)} also "
            f"needs {missing} (collect with `--cameras {cams}`)"
        )
    if cfg.views[0] != dataset.flow_camera:
        raise ValueError(
            f"the layout's head view {cfg.views[0]!r} is not {dataset.root}'s flow camera "
            f"{dataset.flow_camera!r}: the history flow is rendered from the head view"
        )


class LatentBatcher:
    """Model inputs for windows of a dataset (condition latents per variant, future latents)."""

    def __init__(
        self,
        dataset: DemoDataset,
        vae,
        model_cfg: ModelConfig,
        text: TextEncoder | None = None,
        batch_cfg: BatchConfig | None = None,
        seed: int = 0,
        windows_per_episode: int = 10,
        resample_windows: bool = True,
        cache_dir: str | Path | None = None,
        first_step: int = 0,
    ):
        self.ds, self.vae, self.cfg = dataset, vae, model_cfg
        self.text = text or TextEncoder(max_tokens=model_cfg.text_tokens)
        self.batch_cfg = batch_cfg or BatchConfig(
            chunk=model_cfg.chunk,
            future_frames=4,
            future_stride=4,
            cameras=model_cfg.views,
        )
        check_views(dataset, model_cfg)
        if dataset.descriptor_stats is None:
            raise ValueError(f"{dataset.root} has no descriptor statistics")
        if dataset.motion_cfg.history_count != model_cfg.history_count:
            raise ValueError(
                f"{dataset.root} has K = {dataset.motion_cfg.history_count} history intervals, "
                f"the model K = {model_cfg.history_count}: build the model with "
                f"get_preset(...).config(history_count={dataset.motion_cfg.history_count})"
            )
        # what a run reads of the dataset beyond its content (checked when a run resumes)
        self.windows = dict(
            per_episode=int(windows_per_episode),
            resample=bool(resample_windows),
            first_step=int(first_step),
            seed=int(seed),
        )
        # resample_windows=False: the same windows every epoch, so the latent cache is bounded
        # (windows_per_episode per episode) and, after the first epoch, every step is cached
        self.stream = ItemStream(
            WindowSampler(
                dataset.lengths(),
                windows_per_episode,
                seed=seed,
                resample=resample_windows,
                first_step=first_step,  # past a start hold
            )
        )
        states, actions, privileged = [], [], []
        for i in range(len(dataset)):
            ep, _ = dataset[i]
            states.append(ep.state)
            actions.append(ep.action)
            privileged.append(ep.privileged)
        self.state_norm = Normalizer.fit(np.concatenate(states))
        self.action_norm = Normalizer.fit(np.concatenate(actions))
        self.descriptor_stats = dataset.descriptor_stats
        # the recorded target state per episode (None where an episode lacks it), kept for the
        # auxiliary head: its targets and their normaliser come from it when it first asks
        self._privileged = privileged
        self._targets: list[np.ndarray] | None = None
        self.target_norm: Normalizer | None = None
        # the cache is keyed by episode digest, not index: the same episode in another dataset
        # (the linked demonstrations of a merged one) has the same latents
        self._episodes = dataset.episode_digests()
        self.latents = LatentStore()
        self.reused = 0  # latents taken from the caches of other datasets
        self.cache_path = self._layout_digest = None
        if cache_dir is not None:  # the layout hashes the VAE's weights: once, here
            layout = self._layout()
            self._layout_digest = hashlib.sha256(json.dumps(layout).encode()).hexdigest()[:16]
            self.cache_path = Path(cache_dir) / self._cache_name(layout)
            self._load_cache()

    @classmethod
    def for_policy(cls, dataset: DemoDataset, policy: Policy, **kw) -> LatentBatcher:
        """Batches of ``dataset`` as a trained ``policy`` reads them: its frozen VAE, text
        encoder, layout, descriptor statistics, state/action normalisation and, where it has
        one, its target normaliser (``meta["target_norm"]``; not the ones this dataset would
        give), e.g. to measure it on windows it never saw or to train it on more data."""
        b = cls(dataset, policy.vae, policy.cfg, text=policy.text, **kw)
        b.state_norm, b.action_norm = policy.state_norm, policy.action_norm
        b.descriptor_stats = policy.descriptor_stats
        if "target_norm" in policy.meta:
            b.target_norm = Normalizer.from_dict(policy.meta["target_norm"])
        return b

    def encoder(self, variant: str | None = None) -> ObservationEncoder:
        """The observation encoder of the policy this batcher trains (for ``variant``)."""
        cfg = self.cfg if variant is None else self.cfg.with_variant(variant)
        return ObservationEncoder(cfg, self.vae, self.text, self.descriptor_stats, self.state_norm)

    def _layout(self) -> list:
        """What the cached latents depend on besides the data: the frozen VAE, the layout and
        the frame geometry, the history and the future clip."""
        c = self.cfg
        return [
            state_digest(self.vae),
            list(c.views),
            list(c.vae.image_size),
            c.history_count,
            c.condition_pad,
            self.batch_cfg.future_frames,
            self.batch_cfg.future_stride,
        ]

    def _cache_name(self, layout: list) -> str:
        """One file per dataset and ``_layout``."""
        what = [self.ds.fingerprint(), *layout]
        return f"latents-{hashlib.sha256(json.dumps(what).encode()).hexdigest()[:16]}.safetensors"

    def _cache_meta(self) -> dict:
        return {"windows": len(self.latents), "keyed": "episode", "layout": self._layout_digest}

    def _load_cache(self) -> None:
        """This dataset's own cache file, then the latents of its episodes that the caches of
        other datasets with the same layout hold (e.g. the demonstrations a merged dataset
        links in). A file written before the cache was keyed by episode digest holds this
        dataset's episodes by index: read under their digests (and saved so by
        ``save_cache``); other datasets' files of that kind are not read."""
        own, layout = self.cache_path, self._layout_digest
        if own.exists():
            meta = LatentStore.read_meta(own) or {}
            if meta.get("keyed") == "episode":
                self.latents.read(own)
            else:  # keyed by episode index
                digests = self._episodes

                def by_index(key: tuple):
                    i = _episode_slot(key)
                    if not isinstance(key[i], int) or not 0 <= key[i] < len(digests):
                        return None
                    return (*key[:i], digests[key[i]], *key[i + 1 :])

                self.latents.read(own, by_index)
        mine = set(self._episodes)

        def ours(key: tuple):
            return key if key[_episode_slot(key)] in mine else None

        before = len(self.latents)
        for path in sorted(own.parent.glob("latents-*.safetensors")):
            if path == own:
                continue
            meta = LatentStore.read_meta(path) or {}
            if meta.get("keyed") == "episode" and meta.get("layout") == layout:
                self.latents.read(path, ours)
        self.reused = len(self.latents) - before

    def save_cache(self) -> Path | None:
        """Write the latents encoded so far to ``cache_dir`` (None without one): a later batcher
        on the same data, VAE and layout starts with them and skips the frozen VAE, and one on
        another dataset with the same layout takes those of the episodes the two share."""
        if self.cache_path is None:
            return None
        self.cache_path.parent.mkdir(parents=True, exist_ok=True)
        return self.latents.save(self.cache_path, self._cache_meta())

    def policy(self, model):
        """``model`` as a ``Policy`` served with this batcher's VAE, text encoder, statistics,
        normalisation and motion configuration: the policy a training run saves."""
        return Policy(
            model,
            self.vae,
            descriptor_stats=self.descriptor_stats,
            state_norm=self.state_norm,
            action_norm=self.action_norm,
            motion_cfg=self.ds.motion_cfg,
            text_encoder=self.text,
            camera=self.ds.flow_camera,
            # the target estimate's normaliser, so diagnostics read it in metres
            meta=None if self.target_norm is None else {"target_norm": self.target_norm.to_dict()},
        )

    def _vae_encode(self, video: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.vae.encode(video)

    def _cached_batch(self, keys: list[tuple], encode) -> torch.Tensor:
        """The latents of ``keys`` stacked; those not cached yet are computed by one call of
        ``encode(rows)`` on the batch rows that need them (the frozen VAE on a batch: about 4x
        faster on 2 cores than window by window), each key once."""
        first: dict[tuple, int] = {}
        for j, k in enumerate(keys):
            if k not in self.latents and k not in first:
                first[k] = j
        if first:
            rows = list(first.values())
            for k, z in zip(first, encode(rows), strict=True):
                self.latents.put(k, z)
        return torch.stack([self.latents.get(k) for k in keys])

    def inputs(self, items: list[tuple[int, int]], variant: str | None = None):
        """(WAMInputs, future latents (B, C, Ff, h, w), actions (B, H, A), action mask (B, H))."""
        enc = self.encoder(variant)
        cfg = enc.cfg
        b = make_batch(self.ds, items, self.batch_cfg)
        kind = cfg.history_kind
        cond = self._cached_batch(
            [("cond", kind, self._episodes[e], t) for e, t in items],
            lambda rows: enc.condition(b["images"][rows], b["flow_rgb"][rows], b["past_rgb"][rows]),
        )
        clip = self._cached_batch(
            [("future", self._episodes[e], t) for e, t in items],
            lambda rows: self._vae_encode(future_video(b["images"][rows], b["future"][rows], cfg)),
        )  # (B, C, 1 + Ff, h, w): the causal VAE's first latent is O_t alone
        fut = clip[:, :, 1:]
        x = enc.inputs(
            cond,
            b["instruction"],
            b["state"],
            b["features"],
            b["interval_valid"],
            b["acceleration_valid"],
            image=(
                enc.frame_image(b["images"], b["past_rgb"], b["flow_rgb"])
                if cfg.estimator is not None
                else None
            ),
        )
        actions = torch.from_numpy(self.action_norm.normalise(b["actions"]))
        return x, fut, actions, torch.from_numpy(b["action_mask"])

    def precompute(self, batch: int = 32, variant: str | None = None, progress: bool = True) -> int:
        """Encode the latents of every window of the stream's first epoch that the cache lacks
        (with fixed windows: every window training will read), ``batch`` windows per VAE call,
        and save the cache where there is one. Returns how many windows were encoded."""

        kind = self.encoder(variant).cfg.history_kind
        items = self.stream.global_items(0, self.stream.per_epoch)
        todo = [
            (e, t)
            for e, t in items
            if ("cond", kind, self._episodes[e], t) not in self.latents
            or ("future", self._episodes[e], t) not in self.latents
        ]
        todo = list(dict.fromkeys(todo))
        bar = tqdm(total=len(todo), desc="latents", unit="window", disable=not progress)
        for i in range(0, len(todo), batch):
            self.inputs(todo[i : i + batch], variant)
            bar.update(len(todo[i : i + batch]))
        bar.close()
        if todo and self.cache_path is not None:
            self.save_cache()
        return len(todo)

    def step_items(self, step: int, batch: int, rank: int = 0, world: int = 1) -> list:
        """The (episode, step) windows of this process's share of global step ``step``."""
        return self.stream.global_items(step, batch)[local_slice(batch, rank, world)]

    def step_inputs(
        self, step: int, batch: int, rank: int = 0, world: int = 1, variant: str | None = None
    ):
        return self.inputs(self.step_items(step, batch, rank, world), variant)

    def target_states(self, items: list[tuple[int, int]]) -> torch.Tensor:
        """The estimator's standardised targets (B, 6) at the windows' boundaries: the
        target relative to the grip point and its velocity (``ESTIMATE_FIELDS``), from the
        privileged state the demonstrations recorded."""
        if self._targets is None:
            self._targets = [
                target_state(self.ds.entries[i], p) for i, p in enumerate(self._privileged)
            ]
            if self.target_norm is None:
                self.target_norm = Normalizer.fit(np.concatenate(self._targets))
        rows = [self._targets[e][t] for e, t in items]
        return torch.from_numpy(self.target_norm.normalise(np.stack(rows)))
