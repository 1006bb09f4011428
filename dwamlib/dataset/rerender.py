"""An episode's frames rendered again from its recorded joint positions, at another size.

A demonstration records every step's full ``qpos`` (the arm, the fingers, the carrier and the
free target), and nothing else decides what a camera sees: the scene's props, colours and lights
follow from the episode's task and seed (``MovingTargetEnv.reset``). So the frames of any camera
at any size can be had again without running the expert: a finer view for a perception lever
(issue 15) is a render of the data already collected, not a new collection. Rendered at the
recorded size, the frames equal the recorded ones (a test)::

    ep = load_episode(path)
    fine = rerender(ep, "head", (128, 128))         # (T, 128, 128, 3) uint8
    some = rerender(ep, "head", (128, 128), [8, 20])
    rerender_dataset("runs/demos", "runs/demos_128", (128, 128), cameras=("head",))

The frames MuJoCo renders after a physics step show the kinematics of that step's start (2 ms
behind the qpos it leaves), so a re-render differs from the recorded frame in a few edge pixels
(about 0.2 % of a 64 px frame by more than 8 levels); at the reset they are equal.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dwamlib.dataset.collect import _pool_context
from dwamlib.dataset.format import VIEWS_DIR, Episode, load_episode, save_episode, save_views
from dwamlib.sim import make_env
from dwamlib.utils.checks import check_name
from dwamlib.utils.io import atomic_write_json


def rerender(
    episode: Episode,
    camera: str = "head",
    size: tuple[int, int] = (128, 128),
    steps: Sequence[int] | None = None,
) -> np.ndarray:
    """(len(steps), H, W, 3) uint8: the episode's ``camera`` at ``size`` = (H, W) at ``steps``
    (default every step), rendered from its recorded ``qpos`` in its own scene."""
    import mujoco

    meta = episode.meta
    for key in ("task", "seed"):
        if key not in meta:
            raise ValueError(f"the episode's metadata has no {key!r}: it cannot be re-rendered")
    n = len(episode)
    steps = np.arange(n) if steps is None else np.asarray(steps, int).reshape(-1)
    if len(steps) and (steps.min() < 0 or steps.max() >= n):
        raise IndexError(f"steps {steps.min()}..{steps.max()} outside the episode's {n} steps")
    env = make_env(
        meta["task"],
        image_size=tuple(int(s) for s in size),
        cameras=(camera,),
        trajectory=meta.get("motion"),
        visual_shift=meta.get("visual_shift"),
        wrist_camera=camera == "wrist",
    )
    try:
        start_q = meta.get("start_q")
        env.reset(episode.seed, None if start_q is None else np.asarray(start_q))
        nq = env.model.nq
        if episode.qpos.shape[1:] != (nq,):
            raise ValueError(
                f"the episode records qpos of shape {episode.qpos.shape[1:]}, its scene has "
                f"nq = {nq}: it was recorded in another scene"
            )
        out = np.empty((len(steps), int(size[0]), int(size[1]), 3), np.uint8)
        for i, t in enumerate(steps):
            env.data.qpos[:] = episode.qpos[t]
            mujoco.mj_forward(env.model, env.data)
            out[i] = env.render(camera)
        return out
    finally:
        env.close()


def _run_jobs(work, jobs: list, workers: int | None, desc: str, progress: bool) -> None:
    """``work`` on every job, in ``workers`` processes (default: all cores), with a bar."""

    n = workers or os.cpu_count() or 1
    with tqdm(total=len(jobs), desc=desc, disable=not progress) as bar:
        if n == 1 or len(jobs) <= 1:
            for j in jobs:
                work(j)
                bar.update()
        else:
            with _pool_context().Pool(n) as pool:
                for _ in pool.imap_unordered(work, jobs, chunksize=4):
                    bar.update()


def _rerender_work(job: tuple) -> str:
    src, dst, size, cameras = job
    ep = load_episode(src)
    images = {c: rerender(ep, c, size) for c in cameras}
    save_episode(dst, replace(ep, images=images))
    return str(dst)


def rerender_dataset(
    src: str | os.PathLike,
    out: str | os.PathLike,
    size: tuple[int, int],
    *,
    cameras: Sequence[str] | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """The dataset ``src`` with its ``cameras`` (default: those it recorded; any of the
    simulator's, the wrist's too) re-rendered at ``size`` = (H, W) into ``out``: the same
    episodes, states, actions and truth, the frames finer (or coarser). The history flow is
    ``src``'s own (linked, computed from its recorded frames at the flow's compute size), as are
    its descriptor statistics. Resumable: episodes already in ``out`` are kept; the manifest is
    written last. Returns {"episodes", "rendered", "out"}."""
    src, out = Path(src).resolve(), Path(out)
    mpath = src / "manifest.json"
    if not mpath.exists():
        raise FileNotFoundError(f"{mpath} not found: {src} is not a dwamlib dataset")
    if out.resolve() == src:
        raise ValueError("out must be another folder than the dataset it re-renders")
    size = tuple(int(v) for v in size)
    if len(size) != 2 or min(size) < 8:
        raise ValueError(f"size must be (H, W) >= 8, got {size!r}")
    manifest = json.loads(mpath.read_text())
    cameras = tuple(manifest["cameras"] if cameras is None else cameras)
    if manifest["flow_camera"] not in cameras:
        raise ValueError(
            f"cameras {list(cameras)} leave out the flow camera {manifest['flow_camera']!r}"
        )
    for sub in ("episodes", "motion"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    jobs = []
    for e in manifest["episodes"]:
        name = f"{check_name(e['name'], 'an episode name of ' + str(src))}.npz"
        link = out / "motion" / name
        if not link.exists():
            link.symlink_to((src / "motion" / name).resolve())
        if not (out / "episodes" / name).exists():
            jobs.append((src / "episodes" / name, out / "episodes" / name, size, cameras))
    _run_jobs(_rerender_work, jobs, workers, f"re-render at {size[0]}x{size[1]}", progress)
    for extra in ("descriptor_stats.json",):
        if (src / extra).exists():
            shutil.copyfile(src / extra, out / extra)
    if (src / "collect.json").exists():
        settings = json.loads((src / "collect.json").read_text())
        atomic_write_json(
            out / "collect.json", settings | dict(image_size=list(size), cameras=list(cameras))
        )
    new = manifest | dict(image_size=list(size), cameras=list(cameras), rerendered_from=str(src))
    atomic_write_json(out / "manifest.json", new)
    return {"episodes": len(manifest["episodes"]), "rendered": len(jobs), "out": str(out)}


def _add_cameras_work(job: tuple) -> str:
    src, dst, size, cameras = job
    ep = load_episode(src)
    save_views(dst, {c: rerender(ep, c, size) for c in cameras})
    return str(dst)


def add_cameras(
    src: str | os.PathLike,
    out: str | os.PathLike,
    cameras: Sequence[str] = ("wrist",),
    *,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """The dataset ``src`` with ``cameras`` it did not record (e.g. the wrist camera on the FR3
    hand) rendered from its ``qpos`` at its own frame size into ``out``, without copying or
    changing its episodes: ``out``'s episode and motion files link to ``src``'s, the new
    cameras' frames lie in ``out/views/<episode>.npz`` and join each episode's images when
    ``DemoDataset`` loads it. So the episodes keep their digests, and the latents cached for
    ``src``'s training windows serve ``out``'s (``LatentBatcher(cache_dir=...)``): a layout
    with another view (``ModelConfig.views``) trains on the demonstrations already recorded.
    Resumable; the manifest is written last. Returns
    {"episodes", "rendered", "out"}."""
    src, out = Path(src).resolve(), Path(out)
    mpath = src / "manifest.json"
    if not mpath.exists():
        raise FileNotFoundError(f"{mpath} not found: {src} is not a dwamlib dataset")
    if out.resolve() == src:
        raise ValueError("out must be another folder than the dataset it adds cameras to")
    manifest = json.loads(mpath.read_text())
    cameras = tuple(cameras)
    have = [c for c in cameras if c in manifest["cameras"]]
    if have or not cameras:
        raise ValueError(f"{src} records the cameras {manifest['cameras']}: add others, got {have}")
    size = tuple(int(v) for v in manifest["image_size"])
    for sub in ("episodes", "motion", VIEWS_DIR):
        (out / sub).mkdir(parents=True, exist_ok=True)
    jobs = []
    for e in manifest["episodes"]:
        name = f"{check_name(e['name'], 'an episode name of ' + str(src))}.npz"
        for sub in ("episodes", "motion"):
            link = out / sub / name
            if not link.exists():
                link.symlink_to((src / sub / name).resolve())
        if not (out / VIEWS_DIR / name).exists():
            jobs.append((src / "episodes" / name, out / VIEWS_DIR / name, size, cameras))
    _run_jobs(_add_cameras_work, jobs, workers, f"render {','.join(cameras)}", progress)
    for extra in ("descriptor_stats.json", "collect.json"):
        if (src / extra).exists():
            shutil.copyfile(src / extra, out / extra)
    new = manifest | dict(
        cameras=[*manifest["cameras"], *cameras], added_cameras=list(cameras), cameras_from=str(src)
    )
    atomic_write_json(out / "manifest.json", new)
    return {"episodes": len(manifest["episodes"]), "rendered": len(jobs), "out": str(out)}
