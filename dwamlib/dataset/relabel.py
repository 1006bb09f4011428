"""On-policy relabelling (DAgger): the learned policy drives, the privileged expert labels.

A learned policy trained on one stereotyped attempt per episode drifts into states the
demonstrations never show (the measured signature: perception accurate on demonstrated states,
4-6 cm off once the policy's own actions leave them). Relabelling records those states: the
policy runs its chunks as in evaluation (``execute`` actions per query), while the scripted expert
re-plans from wherever the arm is (``ScriptedExpert.resync``) and its command at every step is
stored as that step's action. With ``expert_share`` the expert's own command is executed
instead at that share of steps (DAgger's beta). With ``takeover`` the policy drives only until
that tick (a query it reaches, e.g. its second, from the state its first chunk left) and the
expert drives from there to the end: every stored action from then on is one the expert
executed, so a window's chunk is the expert's own consistent continuation from the policy's
state, where the per-step labels along the policy's path are not (the measured cost of those:
L20 in the README's lever log); the episode's ``train_from`` is the takeover tick, so its
windows start there. Where the demonstrations hold their start pose
first (``CollectConfig.hold_start``) the labels of those first steps are that pose too, as the
demonstrations' are: the expert's moving command there would teach the policy to set off while
it should still watch (the measured cost of that mismatch: L14 in the README's lever log).
Episodes are written in the demonstration format
with ``relabelled: true`` in their metadata; ``merge_relabelled`` builds a dataset of the base
demonstrations (linked, not copied) and the relabelled episodes, whose manifest keeps relabelled
episodes whether or not the policy succeeded (their labels are the expert's).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dwamlib.dataset.collect import (
    CollectConfig,
    EpisodeRecorder,
    collect_config_of,
    compute_motion,
    link_episodes,
    write_manifest,
)
from dwamlib.dataset.format import Episode, episode_name, is_complete, save_episode
from dwamlib.motion import MotionConfig

RELABEL_SEED_OFFSET = 100_000  # relabelled episodes never share a seed with demonstrations


def record_relabelled_episode(
    policy_folder: str | Path,
    task: str,
    seed: int,
    cfg: CollectConfig = CollectConfig(),
    *,
    execute: int = 16,
    expert_share: float = 0.0,
    takeover: int | None = None,
    max_seconds: float = 12.0,
) -> Episode:
    import torch

    from dwamlib.deploy.core import hold_ticks, sim_observation
    from dwamlib.eval.rollout import load_any_policy
    from dwamlib.fr3 import CONTROL_DT
    from dwamlib.sim.expert import ScriptedExpert

    check_takeover(takeover, expert_share, cfg)
    label_hold = int(round(cfg.hold_start / CONTROL_DT))  # the demonstrations' own hold
    torch.set_num_threads(1)
    policy = load_any_policy(policy_folder)
    if hasattr(policy, "cfg"):  # a learned policy: the rollouts must feed its pixel branch
        policy.cfg.check_frames(tuple(cfg.image_size), "the rollouts (the base dataset's size)")
    rec = EpisodeRecorder(task, seed, cfg)
    env = rec.env
    expert = ScriptedExpert(env)
    obs = rec.reset()
    expert.reset()
    history = policy.new_history()
    hold, start = hold_ticks(policy, CONTROL_DT), np.r_[obs.state[:7], 1.0]
    rng = np.random.default_rng([int(seed), 77])
    gen = torch.Generator().manual_seed(int(seed))
    plan: list[np.ndarray] = []
    info = None
    while env.time < max_seconds - 1e-9:
        expert.resync()
        a_expert = expert.act(obs)
        k = round(env.time / CONTROL_DT)
        # the label: what the expert would do here (holding where the demonstrations hold)
        rec.record(obs, start.copy() if k < label_hold else a_expert)
        if policy.camera is not None:
            history.push(obs.images[policy.camera], obs.time)
        if takeover is not None and k >= takeover:  # the expert drives from here on
            plan = [a_expert]
        elif k < hold:  # the policy watches first (Policy.hold_start)
            plan = [start.copy()]
        elif not plan:
            images, extra = sim_observation(policy, obs.images.__getitem__, env)
            chunk = policy.query(
                images,
                obs.state,
                history.observation(),
                obs.instruction,
                generator=gen,
                **extra,
            )
            plan = list(chunk[:execute])
        a = plan.pop(0)
        if expert_share and rng.random() < expert_share:
            a = a_expert
        obs, info = env.step(a)
        if info.done:
            break
    return rec.episode(
        obs,
        info,
        relabelled=True,
        policy=str(policy_folder),
        execute=execute,
        expert_share=expert_share,
        **({} if takeover is None else {"takeover": int(takeover), "train_from": int(takeover)}),
    )


def check_takeover(
    takeover: int | None, expert_share: float = 0.0, cfg: CollectConfig = CollectConfig()
) -> None:
    """A takeover tick is an int >= 1 (the expert drives from there on) outside the start hold
    of demonstrations recorded under ``cfg`` (whose labels are the start pose, not what the
    expert executes); it excludes ``expert_share`` (the expert's share of the policy's ticks)."""
    from dwamlib.fr3 import CONTROL_DT

    if takeover is None:
        return
    label_hold = int(round(cfg.hold_start / CONTROL_DT))
    if isinstance(takeover, bool) or not isinstance(takeover, (int, np.integer)) or takeover < 1:
        raise ValueError(f"takeover must be a control tick >= 1, got {takeover!r}")
    if expert_share:
        raise ValueError(
            f"takeover ({takeover}) and expert_share ({expert_share}) both set: the expert "
            "either shares the policy's ticks or takes over from one"
        )
    if takeover < label_hold:
        raise ValueError(
            f"takeover ({takeover}) falls in the demonstrations' start hold ({label_hold} ticks), "
            "where the labels are the start pose, not what the expert executes"
        )


def _work(job) -> str:
    folder, task, seed, cfg, kw, path = job
    save_episode(path, record_relabelled_episode(folder, task, seed, cfg, **kw))
    return str(path)


def merge_relabelled(
    base: str | Path,
    policy_folder: str | Path,
    tasks: list[str],
    episodes: int,
    out: str | Path,
    *,
    cfg: CollectConfig | None = None,
    seed_offset: int = RELABEL_SEED_OFFSET,
    workers: int | None = None,
    progress: bool = True,
    **kw,
) -> dict:
    """``out`` = the demonstrations of ``base`` (linked) + ``episodes`` relabelled rollouts of
    ``policy_folder`` per task (seeds from ``seed_offset``), with history flow and a manifest.
    ``cfg`` None: the rollouts are recorded as ``base`` was (``collect_config_of``: its cameras,
    image size, scene, start jitter and start hold). ``kw`` goes to
    ``record_relabelled_episode`` (``execute``, ``expert_share``, ``takeover``, ``max_seconds``).
    Resumable: existing complete episodes are kept."""
    import json

    base, out = Path(base).resolve(), Path(out)
    manifest = json.loads((base / "manifest.json").read_text())
    if cfg is None:
        cfg = collect_config_of(manifest)
    # named before the demonstrations are linked or any rollout runs
    check_takeover(kw.get("takeover"), kw.get("expert_share", 0.0), cfg)
    motion_cfg = MotionConfig.from_dict(manifest["motion"])
    link_episodes(base, out, manifest)  # the demonstrations and their flow
    jobs = []
    for t in tasks:
        for i in range(episodes):
            seed = seed_offset + i
            path = out / "episodes" / f"{episode_name(t, seed)}.npz"
            if not is_complete(path):
                jobs.append((str(policy_folder), t, seed, cfg, kw, path))
    workers = max(1, min(workers or (os.cpu_count() or 1), len(jobs) or 1))
    bar = tqdm(total=len(jobs), desc="relabel", unit="episode", disable=not progress or not jobs)
    if workers == 1:
        for j in jobs:
            _work(j)
            bar.update()
    elif jobs:
        with mp.get_context("spawn").Pool(workers) as pool:
            for _ in pool.imap_unordered(_work, jobs):
                bar.update()
    bar.close()
    compute_motion(out, cfg.flow_camera, motion_cfg, workers=workers, progress=progress)
    return write_manifest(out, cfg, motion_cfg) | {"relabelled": len(jobs)}
