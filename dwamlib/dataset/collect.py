"""Demonstration collection: ``python -m dwamlib collect --tasks all --episodes N --out DIR``.

Each episode is the scripted expert acting in the simulator; it is written atomically, so an
interrupted collection resumes by skipping the episodes already on disk. Episodes run in parallel
worker processes. Afterwards the history flow of every episode is precomputed with
``dwamlib.motion`` and the descriptor statistics are fitted on the training split.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dwamlib.dataset.format import (
    Episode,
    episode_name,
    is_complete,
    load_episode,
    save_episode,
    split_of,
)
from dwamlib.motion import DescriptorStats, EpisodeMotion, MotionConfig, precompute_episode
from dwamlib.utils.io import atomic_write_json


@dataclass(frozen=True)
class CollectConfig:
    image_size: tuple[int, int] = (64, 64)
    cameras: tuple[str, ...] = ("head", "side")
    motion: str | None = None  # None: each task's own motion; "domino-1|2|3"
    visual_shift: str | None = None
    flow_camera: str = "head"


def record_episode(task: str, seed: int, cfg: CollectConfig = CollectConfig()) -> Episode:
    """Run the scripted expert on (task, seed) and return the recorded episode."""
    from dwamlib.sim import make_env
    from dwamlib.sim.expert import ScriptedExpert

    env = make_env(
        task,
        image_size=tuple(cfg.image_size),
        cameras=tuple(cfg.cameras),
        motion=cfg.motion,
        visual_shift=cfg.visual_shift,
    )
    expert = ScriptedExpert(env)
    obs = env.reset(seed)
    expert.reset()
    images = {c: [] for c in cfg.cameras}
    state, action, times, qpos = [], [], [], []
    while True:
        a = expert.act(obs)
        for c in cfg.cameras:
            images[c].append(obs.images[c])
        state.append(obs.state)
        action.append(a)
        times.append(obs.time)
        qpos.append(env.data.qpos.copy())
        obs, info = env.step(a)
        if info.done:
            break
    meta = dict(
        task=task,
        level=env.task.level,
        seed=int(seed),
        instruction=obs.instruction,
        success=bool(info.success),
        failure_reason=info.failure_reason,
        manipulation_score=float(info.manipulation_score),
        steps=len(times),
        duration=float(env.time),
        split=split_of(seed),
        params=_jsonable(env.params.description),
        motion=cfg.motion,
        visual_shift=cfg.visual_shift,
    )
    env.close()
    return Episode(
        {c: np.stack(v) for c, v in images.items()},
        np.stack(state),
        np.stack(action).astype(np.float32),
        np.asarray(times),
        np.stack(qpos),
        meta,
    )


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
) -> dict:
    """Collect ``episodes`` expert episodes per task into ``out`` (resumable). Returns a summary."""
    from tqdm.auto import tqdm

    from dwamlib.sim import TASKS

    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; the tasks are {', '.join(TASKS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    (out / "motion").mkdir(parents=True, exist_ok=True)
    jobs, skipped = [], 0
    cfg_dict = asdict(cfg)
    for t in tasks:
        for s in range(seed_offset, seed_offset + episodes):
            if is_complete(out / "episodes" / f"{episode_name(t, s)}.npz"):
                skipped += 1
            else:
                jobs.append((t, s, str(out), cfg_dict))
    workers = workers or max(1, min(len(jobs), os.cpu_count() or 1))
    results = []
    if jobs:
        bar = tqdm(total=len(jobs), desc="collect", unit="episode", disable=not progress)
        if workers == 1:
            for j in jobs:
                results.append(_work(j))
                bar.update()
        else:
            with _pool_context().Pool(workers) as pool:
                for r in pool.imap_unordered(_work, jobs):
                    results.append(r)
                    bar.update()
        bar.close()
    # history flow beside every episode, then descriptor statistics on the training split
    names = sorted(p.stem for p in (out / "episodes").glob("*.npz"))
    mjobs = []
    mdict = {**motion_cfg.to_dict(), "_camera": cfg.flow_camera}
    for n in names:
        mp_path = out / "motion" / f"{n}.npz"
        if not is_complete_motion(mp_path, motion_cfg):
            mjobs.append((out / "episodes" / f"{n}.npz", mp_path, dict(mdict)))
    if mjobs:
        bar = tqdm(total=len(mjobs), desc="history flow", unit="episode", disable=not progress)
        if workers == 1:
            for j in mjobs:
                _motion_work(j)
                bar.update()
        else:
            with _pool_context().Pool(workers) as pool:
                for _ in pool.imap_unordered(_motion_work, mjobs):
                    bar.update()
        bar.close()
    summary = write_manifest(out, cfg, motion_cfg)
    summary.update(collected=len(results), skipped=skipped)
    return summary


def is_complete_motion(path: Path, motion_cfg: MotionConfig) -> bool:
    try:
        EpisodeMotion.load(path, motion_cfg)
        return True
    except Exception:
        return False


def write_manifest(out: Path, cfg: CollectConfig, motion_cfg: MotionConfig) -> dict:
    """Index every episode, fit descriptor statistics on the training split, write the manifest."""
    entries, feats, ivs, avs = [], [], [], []
    for p in sorted((out / "episodes").glob("*.npz")):
        ep = load_episode(p)
        m = ep.meta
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
        if m["split"] == "train" and m["success"]:
            em = EpisodeMotion.load(out / "motion" / f"{p.stem}.npz", motion_cfg)
            f, iv, av = em.descriptors()
            feats.append(f)
            ivs.append(iv)
            avs.append(av)
    stats = None
    if feats:
        stats = DescriptorStats.fit(np.concatenate(feats), np.concatenate(ivs), np.concatenate(avs))
        stats.save(out / "descriptor_stats.json")
    manifest = dict(
        format_version=1,
        cameras=list(cfg.cameras),
        image_size=list(cfg.image_size),
        flow_camera=cfg.flow_camera,
        control_hz=20,
        motion=motion_cfg.to_dict(),
        task_motion=cfg.motion,
        visual_shift=cfg.visual_shift,
        episodes=entries,
    )
    atomic_write_json(out / "manifest.json", manifest)
    n_ok = sum(e["success"] for e in entries)
    return dict(
        episodes=len(entries), successes=n_ok, descriptor_stats=stats is not None, out=str(out)
    )
