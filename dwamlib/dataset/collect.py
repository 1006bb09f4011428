"""Demonstration collection: ``python -m dwamlib collect --tasks all --episodes N --out DIR``.

Each episode is the scripted expert acting in the simulator; it is written atomically, so an
interrupted collection resumes by skipping the episodes already on disk. Episodes run in parallel
worker processes. Afterwards the history flow of every episode is precomputed with
``dwamlib.motion`` and the descriptor statistics are fitted on the training split.
``derive_motion`` gives the same episodes another motion configuration (the history-length,
stride and rendering-scale experiment) without recording them again.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dwamlib.dataset.dataset import DemoDataset
from dwamlib.dataset.format import (
    Episode,
    episode_name,
    is_complete,
    load_episode,
    save_episode,
    split_of,
)
from dwamlib.fr3 import CONTROL_DT, DEFAULT_IMAGE_SIZE
from dwamlib.model.config import drop_retired
from dwamlib.motion import DescriptorStats, EpisodeMotion, MotionConfig, precompute_episode
from dwamlib.sim import TASKS, make_env
from dwamlib.sim.expert import ScriptedExpert
from dwamlib.utils.checks import check_name
from dwamlib.utils.io import atomic_write_json


@dataclass(frozen=True)
class CollectConfig:
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    cameras: tuple[str, ...] = ("head", "side")
    trajectory: str | None = None  # None: each task's own carrier path; "domino-1|2|3"
    visual_shift: str | None = None
    flow_camera: str = "head"
    # the expert first holds its start pose for this many s (gripper open) while the target
    # moves on, then intercepts: demonstrations of a policy that watches before it acts
    # (``Policy.hold_start``); 0: it moves from the first step
    hold_start: float = 0.0

    def __post_init__(self):
        """Every setting checked before a run records it (a typo must not poison ``--out``)."""
        size = tuple(self.image_size)
        if len(size) != 2 or any(not (isinstance(v, int) and v >= 8) for v in size):
            raise ValueError(f"CollectConfig.image_size must be (H, W) >= 8 px, got {size!r}")
        object.__setattr__(self, "image_size", size)
        cams = tuple(self.cameras)
        bad = [c for c in cams if c not in RECORDABLE_CAMERAS]
        if bad or not cams or len(set(cams)) != len(cams):
            raise ValueError(
                f"CollectConfig.cameras: unknown, repeated or no cameras {list(cams)}; cameras: "
                f"{list(RECORDABLE_CAMERAS)}"
            )
        object.__setattr__(self, "cameras", cams)
        if self.flow_camera not in cams:
            raise ValueError(
                f"CollectConfig.flow_camera {self.flow_camera!r} must be one of the recorded "
                f"cameras {list(cams)} (the history flow is computed from its frames)"
            )
        t = self.trajectory
        if t is not None and t != "task" and t not in ("domino-1", "domino-2", "domino-3"):
            raise ValueError(
                f"CollectConfig.trajectory must be None, 'task' or 'domino-1|2|3', got {t!r}"
            )
        v = self.hold_start
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ValueError(f"CollectConfig.hold_start must be a finite number >= 0, got {v!r}")


# the collection levers of the competent-policy study that the recipe does not keep
# (docs/levers.md): start poses jittered around home, recovery demonstrations (a deliberately
# missed first attempt); a manifest records them only when in use
RETIRED_COLLECT = {"start_jitter": 0.0, "miss_first": 0.0}

# the cameras a dataset can record (dwamlib.sim.scene.CAMERAS and the hand's wrist camera)
RECORDABLE_CAMERAS = ("head", "side", "wrist")


class EpisodeRecorder:
    """The steps of one episode in the demonstration format: the observation before each action
    (camera frames, state, time, full simulator state, privileged target state) and the action
    stored for it (``record_episode``: what the expert did)."""

    def __init__(self, task: str, seed: int, cfg: CollectConfig):
        self.task, self.seed, self.cfg = task, int(seed), cfg
        self.env = make_env(
            task,
            image_size=tuple(cfg.image_size),
            cameras=tuple(cfg.cameras),
            trajectory=cfg.trajectory,
            visual_shift=cfg.visual_shift,
        )
        self.steps: dict[str, list] = {
            k: [] for k in ("state", "action", "time", "qpos", "privileged")
        }
        self.images: dict[str, list] = {c: [] for c in cfg.cameras}

    def reset(self):
        return self.env.reset(self.seed)

    def record(self, obs, action: np.ndarray) -> None:
        env = self.env
        for c in self.cfg.cameras:
            self.images[c].append(obs.images[c])
        for k, v in (
            ("state", obs.state),
            ("action", action),
            ("time", obs.time),
            ("qpos", env.data.qpos.copy()),
            ("privileged", env.privileged_state()),
        ):
            self.steps[k].append(v)

    def episode(self, obs, info, **meta) -> Episode:
        """The recorded episode (``obs``, ``info``: the last observation and step); closes the
        simulator. ``meta`` adds to the standard metadata."""
        env, s = self.env, self.steps
        meta = dict(
            task=self.task,
            level=env.task.level,
            seed=self.seed,
            instruction=obs.instruction,
            success=bool(info.success) if info else False,
            failure_reason=info.failure_reason if info else None,
            manipulation_score=float(env.manipulation_score()),
            steps=len(s["time"]),
            duration=float(env.time),
            split=split_of(self.seed),
            params=_jsonable(env.params.description),
            motion=self.cfg.trajectory,  # the on-disk key of the trajectory
            visual_shift=self.cfg.visual_shift,
            **meta,
        )
        env.close()
        return Episode(
            {c: np.stack(v) for c, v in self.images.items()},
            np.stack(s["state"]),
            np.stack(s["action"]).astype(np.float32),
            np.asarray(s["time"]),
            np.stack(s["qpos"]),
            meta,
            np.stack(s["privileged"]),
        )


def record_episode(task: str, seed: int, cfg: CollectConfig = CollectConfig()) -> Episode:
    """Run the scripted expert on (task, seed) and return the recorded episode."""

    if not (np.isfinite(cfg.hold_start) and cfg.hold_start >= 0):
        raise ValueError(f"hold_start must be a finite time >= 0 s, got {cfg.hold_start!r}")
    rec = EpisodeRecorder(task, seed, cfg)
    expert = ScriptedExpert(rec.env)
    obs = rec.reset()
    expert.reset()
    hold, k = int(round(cfg.hold_start / CONTROL_DT)), 0
    start = np.r_[obs.state[:7], 1.0].astype(np.float64)
    while True:
        a = start.copy() if k < hold else expert.act(obs)  # the expert re-plans from now
        k += 1
        rec.record(obs, a)
        obs, info = rec.env.step(a)
        if info.done:
            break
    return rec.episode(obs, info)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[k] = v
    return out


def _work(job: tuple) -> tuple[str, int, bool]:
    task, seed, out, cfg_dict = job
    cfg = CollectConfig(**cfg_dict)
    path = Path(out) / "episodes" / f"{episode_name(task, seed)}.npz"
    ep = record_episode(task, seed, cfg)
    save_episode(path, ep)
    return task, seed, ep.success


def _motion_work(job: tuple) -> str:
    ep_path, motion_path, mcfg = job
    ep = load_episode(ep_path)
    cam = mcfg.pop("_camera")
    em = precompute_episode(ep.images[cam], ep.time, MotionConfig.from_dict(mcfg))
    em.save(motion_path)
    return str(motion_path)


def _pool_context():
    """fork on Linux (workers build their own simulators and GL contexts), spawn elsewhere."""
    return mp.get_context("fork" if os.name == "posix" and hasattr(os, "fork") else "spawn")


def collect(
    tasks: list[str],
    episodes: int,
    out: str | os.PathLike,
    *,
    cfg: CollectConfig = CollectConfig(),
    workers: int | None = None,
    seed_offset: int = 0,
    motion_cfg: MotionConfig = MotionConfig(),
    progress: bool = True,
    base: str | os.PathLike | None = None,
) -> dict:
    """Collect ``episodes`` expert episodes per task into ``out`` (resumable). Returns a summary.
    ``base``: a dataset recorded with the same settings whose episodes and flow are linked in
    first (more episodes join it without recording it again)."""

    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; the tasks are {', '.join(TASKS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    check_collect_folder(out, cfg, motion_cfg)
    if base is not None:
        link_base(base, out, cfg, motion_cfg)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "collect.json", _settings(cfg, motion_cfg))
    (out / "motion").mkdir(parents=True, exist_ok=True)
    jobs, skipped = [], 0
    cfg_dict = asdict(cfg)
    for t in tasks:
        for s in range(seed_offset, seed_offset + episodes):
            if is_complete(out / "episodes" / f"{episode_name(t, s)}.npz"):
                skipped += 1
            else:
                jobs.append((t, s, str(out), cfg_dict))
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs) or 1, os.cpu_count() or 1))
    results = []
    if jobs:
        bar = tqdm(total=len(jobs), desc="collect", unit="episode", disable=not progress)
        if n_workers == 1:
            for j in jobs:
                results.append(_work(j))
                bar.update()
        else:
            with _pool_context().Pool(n_workers) as pool:
                for r in pool.imap_unordered(_work, jobs):
                    results.append(r)
                    bar.update()
        bar.close()
    compute_motion(out, cfg.flow_camera, motion_cfg, workers=workers, progress=progress)
    summary = write_manifest(out, cfg, motion_cfg)
    summary.update(collected=len(results), skipped=skipped)
    return summary


def link_episodes(base: str | os.PathLike, out: str | os.PathLike, manifest: dict | None = None):
    """Link every episode of the dataset ``base`` and its flow into ``out`` (kept where already
    there); ``manifest``: ``base``'s, where the caller has read it already."""
    base, out = Path(base).resolve(), Path(out)
    if manifest is None:
        manifest = _read_json(base / "manifest.json")
    for sub in ("episodes", "motion"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for e in manifest["episodes"]:
        check_name(e["name"], f"{base / 'manifest.json'}: the episode name")
        for sub in ("episodes", "motion"):
            dst = out / sub / f"{e['name']}.npz"
            if not dst.exists():
                dst.symlink_to(base / sub / f"{e['name']}.npz")


def link_dataset(src: str | os.PathLike, out: str | os.PathLike) -> dict:
    """The dataset ``src`` in ``out`` without copying: its episodes and flow linked, its
    manifest and descriptor statistics copied (a recipe's demonstrations from an imported
    dataset). ``src`` must be a loadable dataset with training episodes."""

    src, out = Path(src).resolve(), Path(out)
    train = DemoDataset(src, "train")  # names what is wrong with src
    if len(train) == 0:
        raise ValueError(f"{src} has no successful training episode to learn from")
    manifest = _read_json(src / "manifest.json")
    link_episodes(src, out, manifest)
    if (src / "descriptor_stats.json").exists():
        shutil.copyfile(src / "descriptor_stats.json", out / "descriptor_stats.json")
    atomic_write_json(out / "manifest.json", {**manifest, "linked_from": str(src)})
    n_ok = sum(bool(e["success"]) for e in manifest["episodes"])
    return dict(episodes=len(manifest["episodes"]), successes=n_ok, out=str(out), source=str(src))


def link_base(
    base: str | os.PathLike, out: Path, cfg: CollectConfig, motion_cfg: MotionConfig
) -> None:
    """``collect(base=...)``: refuse a base recorded otherwise, then link its episodes in."""
    path = Path(base) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: the base must be a collected dataset")
    m = _read_json(path)
    have = json.loads(
        json.dumps(_settings(collect_config_of(m), MotionConfig.from_dict(m["motion"])))
    )
    want = json.loads(json.dumps(_settings(cfg, motion_cfg)))
    diff = _settings_diff(have, want, union=True)
    if diff:
        raise ValueError(
            f"{base} was recorded with other settings ({', '.join(diff)}): "
            + "; ".join(f"{k}: {have.get(k)!r} there, {want.get(k)!r} here" for k in diff)
        )
    link_episodes(base, out, m)


def _settings_diff(have: dict, want: dict, *, union: bool) -> list[str]:
    """The keys whose values differ between two ``_settings`` records (as JSON holds them).
    ``union``: a key either lacks counts as differing (both were written by this dwamlib);
    otherwise only ``want``'s keys that ``have`` records are compared (an older manifest
    predates the settings added since)."""
    keys = sorted(set(have) | set(want)) if union else [k for k in want if k in have]
    return [k for k in keys if have.get(k) != want.get(k)]


def _settings(cfg: CollectConfig, motion_cfg: MotionConfig) -> dict:
    """What a dataset's episodes and motion depend on, as the manifest records it."""
    return dict(
        cameras=list(cfg.cameras),
        image_size=list(cfg.image_size),
        flow_camera=cfg.flow_camera,
        task_motion=cfg.trajectory,  # the on-disk key of the trajectory
        visual_shift=cfg.visual_shift,
        motion=motion_cfg.to_dict(),
    ) | ({"hold_start": cfg.hold_start} if cfg.hold_start else {})


def collect_config_of(manifest: dict) -> CollectConfig:
    """The ``CollectConfig`` a dataset was recorded with, from its manifest (``_settings``'s
    keys; the settings a manifest predates take their defaults). A dataset recorded with a
    retired lever of the competent-policy study (``RETIRED_COLLECT``) is refused, naming the
    commit that still reads it."""
    drop_retired(dict(manifest), "this dataset", RETIRED_COLLECT)
    d = CollectConfig()
    return CollectConfig(
        image_size=tuple(manifest.get("image_size", d.image_size)),
        cameras=tuple(manifest.get("cameras", d.cameras)),
        trajectory=manifest.get("task_motion", d.trajectory),
        visual_shift=manifest.get("visual_shift", d.visual_shift),
        flow_camera=manifest.get("flow_camera", d.flow_camera),
        hold_start=float(manifest.get("hold_start", d.hold_start)),
    )


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); move it away to collect here") from None


def check_collect_folder(out: Path, cfg: CollectConfig, motion_cfg: MotionConfig) -> None:
    """Refuse to collect into a folder that is not this dataset: one whose ``manifest.json`` or
    ``descriptor_stats.json`` belongs to something else (the shipped artefacts in ``data/``),
    or a dataset recorded with other settings (a rerun would mix two kinds of episodes under a
    manifest that claims one). The error names the differing field and the way out."""
    manifest, started = out / "manifest.json", out / "collect.json"
    if manifest.exists():
        m = _read_json(manifest)
        if not {"format_version", "episodes", "cameras"} <= set(m):
            raise ValueError(
                f"{manifest} is not a dataset manifest (it has {sorted(m)[:5]}...): {out} holds "
                "something else (the shipped artefacts?); collect into a new folder, e.g. "
                "--out data/demos"
            )
    elif (out / "descriptor_stats.json").exists() and not started.exists():
        raise ValueError(
            f"{out} holds descriptor_stats.json but no dataset manifest: it is not a dataset "
            "folder; collect into a new folder, e.g. --out data/demos"
        )
    want = json.loads(json.dumps(_settings(cfg, motion_cfg)))  # as JSON holds it
    for path in (manifest, started):
        if not path.exists():
            continue
        have = _read_json(path)
        diff = _settings_diff(have, want, union=False)
        if diff:
            what = "; ".join(
                f"{k}: the folder has {have[k]!r}, this run asks {want[k]!r}" for k in diff
            )
            raise ValueError(
                f"{out} was collected with other settings ({what}). Rerun with the folder's "
                "settings to resume it, or collect into a new --out (derive_motion gives the "
                "same episodes another motion configuration)"
            )


def compute_motion(
    out: Path,
    flow_camera: str,
    motion_cfg: MotionConfig,
    *,
    workers: int | None = None,
    progress: bool = True,
) -> int:
    """History flow beside every episode of ``out`` (``out/motion``), skipping files already
    computed with ``motion_cfg``. Returns the number of episodes computed."""

    out = Path(out)
    (out / "motion").mkdir(parents=True, exist_ok=True)
    names = sorted(p.stem for p in (out / "episodes").glob("*.npz"))
    mdict = {**motion_cfg.to_dict(), "_camera": flow_camera}
    jobs = [
        (out / "episodes" / f"{n}.npz", out / "motion" / f"{n}.npz", dict(mdict))
        for n in names
        if not is_complete_motion(out / "motion" / f"{n}.npz", motion_cfg)
    ]
    if jobs:
        workers = workers or max(1, min(len(jobs), os.cpu_count() or 1))
        bar = tqdm(total=len(jobs), desc="history flow", unit="episode", disable=not progress)
        if workers == 1:
            for j in jobs:
                _motion_work(j)
                bar.update()
        else:
            with _pool_context().Pool(workers) as pool:
                for _ in pool.imap_unordered(_motion_work, jobs):
                    bar.update()
        bar.close()
    return len(jobs)


def derive_motion(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    motion_cfg: MotionConfig,
    *,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """The dataset ``src`` with its history flow recomputed under ``motion_cfg`` (another K,
    Delta or rendering scale) in ``dst``: the episodes are linked, not copied; motion files,
    descriptor statistics and the manifest are new. Resumable. Returns a summary."""
    src, dst = Path(src).resolve(), Path(dst)
    mpath = src / "manifest.json"
    if not mpath.exists():
        raise FileNotFoundError(f"{mpath} not found: is {src} a dwamlib dataset?")
    manifest = json.loads(mpath.read_text())
    dst.mkdir(parents=True, exist_ok=True)
    link = dst / "episodes"
    if link.is_symlink() or link.exists():
        if link.resolve() != (src / "episodes").resolve():
            raise FileExistsError(f"{link} exists and is not a link to {src / 'episodes'}")
    else:
        link.symlink_to(src / "episodes", target_is_directory=True)
    computed = compute_motion(
        dst, manifest["flow_camera"], motion_cfg, workers=workers, progress=progress
    )
    manifest["motion"] = motion_cfg.to_dict()
    manifest["derived_from"] = str(src)
    stats = fit_descriptor_stats(dst, manifest["episodes"], motion_cfg)
    atomic_write_json(dst / "manifest.json", manifest)
    return dict(
        episodes=len(manifest["episodes"]),
        computed=computed,
        descriptor_stats=stats is not None,
        out=str(dst),
    )


def fit_descriptor_stats(
    out: Path, entries: list[dict], motion_cfg: MotionConfig
) -> DescriptorStats | None:
    """Standardisation statistics over the successful training episodes, saved
    beside them."""
    feats, ivs, avs = [], [], []
    for e in entries:
        if e["split"] == "train" and e["success"]:
            em = EpisodeMotion.load(Path(out) / "motion" / f"{e['name']}.npz", motion_cfg)
            f, iv, av = em.descriptors()
            feats.append(f)
            ivs.append(iv)
            avs.append(av)
    if not feats:
        return None
    stats = DescriptorStats.fit(np.concatenate(feats), np.concatenate(ivs), np.concatenate(avs))
    stats.save(Path(out) / "descriptor_stats.json")
    return stats


def is_complete_motion(path: Path, motion_cfg: MotionConfig) -> bool:
    try:
        EpisodeMotion.load(path, motion_cfg)
        return True
    except Exception:
        return False


def _manifest_order():
    """The sort key of ``write_manifest``: a linked episode by its base's manifest order, then
    the folder's own episodes by name."""
    orders: dict[Path, dict[str, int]] = {}

    def key(p: Path) -> tuple:
        if not p.is_symlink():
            return (1, "", 0, p.name)
        base = Path(os.readlink(p)).parent.parent  # link_episodes: base / "episodes" / name
        if base not in orders:
            path = base / "manifest.json"
            names = [e["name"] for e in _read_json(path)["episodes"]] if path.exists() else []
            orders[base] = {n: i for i, n in enumerate(names)}
        return (0, str(base), orders[base].get(p.stem, len(orders[base])), p.name)

    return key


def write_manifest(out: Path, cfg: CollectConfig, motion_cfg: MotionConfig) -> dict:
    """Index every episode, fit descriptor statistics on the training split, write the manifest.
    The episodes linked in from a base (``collect(base=...)``) come first,
    in the base's own order, then the folder's own in name order: a merge begins with its base's
    episodes as the base lists them, so the windows a ``WindowSampler`` draws for them are the
    base's and their cached latents serve the merge (``LatentBatcher``)."""
    entries = []
    paths = sorted((out / "episodes").glob("*.npz"), key=_manifest_order())
    for p in paths:
        m = load_episode(p).meta
        entries.append(
            dict(
                name=p.stem,
                task=m["task"],
                level=m["level"],
                seed=m["seed"],
                split=m["split"],
                success=m["success"],
                steps=m["steps"],
                instruction=m["instruction"],
                failure_reason=m["failure_reason"],
            )
        )
    stats = fit_descriptor_stats(out, entries, motion_cfg)
    manifest = dict(format_version=1, control_hz=20, **_settings(cfg, motion_cfg), episodes=entries)
    atomic_write_json(out / "manifest.json", manifest)
    n_ok = sum(e["success"] for e in entries)
    return dict(
        episodes=len(entries), successes=n_ok, descriptor_stats=stats is not None, out=str(out)
    )
