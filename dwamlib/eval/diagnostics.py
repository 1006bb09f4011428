"""Two diagnostics of what a policy's precision and motion awareness are worth.

``along_track``: the ambiguous-pair test. Seeds 2k and 2k + 1 show the same first frame with the
target moving in opposite directions. At a few times of each episode (synchronous protocol) the
gripper's offset from the target is projected on the target's direction of motion: the
along-track error. A policy that uses motion lags or leads the target by a similar amount
whichever way it moves (the pair's errors agree); one that heads for the same place either way is
ahead in one episode and behind in the other (its errors are anti-correlated, opposite in sign).

``noise_sensitivity``: success against N(0, sigma) rad added to every executed joint target
(``EvalConfig.action_noise``): how precise must a policy be to grasp a moving target?

``open_loop_error``: how far a DynamicWAM policy's sampled chunks lie from the demonstrations'
on windows of a dataset split (no simulator): equal on training and unseen windows means the
policy underfits (more steps, capacity or better inputs help, more data of the same kind does
not); lower on training windows means it overfits.

``grasp_timing``: when and how far from the target a policy first commands its gripper shut
(synchronous protocol): a policy that closes at the demonstrations' time whatever the distance
replays their schedule instead of looking.

``estimate_study``: for a policy with a target estimator (``ModelConfig.estimator``), how
far its estimate of the target lies from the truth in closed loop, and what the
same weights achieve when the estimate is replaced by the true relative target state (plus
N(0, sigma) in standardised units): the success a better estimator could buy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dwamlib.baselines.data import load_steps
from dwamlib.baselines.policy import frames_tensor
from dwamlib.dataset import DemoDataset
from dwamlib.fr3 import CONTROL_DT, relative_target
from dwamlib.model.inputs import Normalizer
from dwamlib.model.sampling import predict
from dwamlib.rollout import (
    DIAGNOSTIC_SECONDS,
    EVAL_SEED_OFFSET,
    EstimateProbe,
    EvalConfig,
    evaluate,
    load_any_policy,
    run_episode,
    run_with_probe,
    summarise,
)
from dwamlib.sim import make_env
from dwamlib.sim.expert import ScriptedExpert
from dwamlib.train.data import LatentBatcher
from dwamlib.train.estimator import target_norm_of


def open_loop_items(
    lengths, windows: int, seed: int = 0, first_step: int = 0
) -> list[tuple[int, int]]:
    """The (episode, step) chunk boundaries ``open_loop_error`` and
    ``reference_open_loop_error`` measure: ``windows`` seeded draws over episodes of these
    ``lengths``, then a step within each (the same items for the same split and seed), from
    ``first_step`` on (an episode's last step where it is shorter; 0 gives the draws of
    before this option)."""
    if first_step < 0:
        raise ValueError(f"first_step must be >= 0, got {first_step}")
    lengths = np.asarray(lengths)
    rng = np.random.default_rng([seed, 11])
    eps = rng.integers(0, len(lengths), windows)
    items = []
    for e in eps:
        lo = min(first_step, int(lengths[e]) - 1)
        items.append((int(e), lo + int(rng.integers(0, lengths[e] - lo))))
    return items


def _chunk_errors(pred: np.ndarray, true: np.ndarray, mask: np.ndarray) -> tuple[float, ...]:
    """Summed absolute joint error (joints 1-7) over valid steps and over the first 4, with
    their counts."""
    e = np.abs(pred[..., :7] - true[..., :7]).mean(-1)
    return (
        float(e[mask].sum()),
        int(mask.sum()),
        float(e[:, :4][mask[:, :4]].sum()),
        int(mask[:, :4].sum()),
    )


def reference_open_loop_error(
    policy, data, split: str = "train", windows: int = 96, seed: int = 0, first_step: int = 0
):
    """``open_loop_error`` of a reference policy (``dwamlib.baselines``) on the same windows:
    its chunk from each boundary's state, task and privileged target state (the images of the
    image reference) against the demonstrated chunk."""

    steps = load_steps(data, split, policy.camera)
    starts, lengths = steps.episodes()
    items = open_loop_items(lengths, windows, seed, first_step)
    idx = np.array([starts[e] + s for e, s in items])
    true, mask = steps.chunks(idx, policy.cfg.chunk)
    sums = np.zeros(4)
    for i in range(0, len(idx), 256):
        b = idx[i : i + 256]
        vec = torch.from_numpy(policy.features(steps.state[b], steps.task[b], steps.privileged[b]))
        frames = None
        if policy.camera is not None:
            earlier = steps.images[steps.earlier(b, policy.cfg.frame_gap)]
            frames = frames_tensor(np.stack([earlier, steps.images[b]], 1))
        with torch.no_grad():
            pred = policy.action_norm.denormalise(policy.net(vec, frames).numpy())
        sums += _chunk_errors(pred, true[i : i + 256], mask[i : i + 256])
    return {
        "split": split,
        "windows": len(idx),
        "mae_rad": sums[0] / sums[1],
        "mae_first4_rad": sums[2] / sums[3],
        **({"first_step": first_step} if first_step else {}),
    }


def open_loop_error(
    policy,
    data,
    split: str = "train",
    windows: int = 96,
    seed: int = 0,
    batch: int = 16,
    truth: bool = False,
    first_step: int = 0,
) -> dict:
    """Mean absolute joint error (rad) of ``policy``'s sampled chunks against the demonstrated
    chunks at ``windows`` random boundaries of ``data``'s ``split`` (seeded; the policy's own
    VAE, layout and normalisation): over every valid step of the chunk and over its first 4
    (what a 4-action protocol would execute). Joint 7 (the gripper) is left out. With
    ``truth`` the estimate of a policy with an estimator is replaced by the recorded true
    target (how precise is the action expert when its token is right? The privileged
    references reach about 0.01 rad). ``first_step`` draws the boundaries from that step of
    each episode on (past a start hold in which a policy that watches first never queries)."""

    ds = DemoDataset(data, split)
    if len(ds) == 0:
        raise ValueError(f"{data} has no successful {split} episodes")
    batcher = LatentBatcher.for_policy(ds, policy)
    items = open_loop_items(ds.lengths(), windows, seed, first_step)
    err_all, err_first, n_all, n_first = 0.0, 0.0, 0, 0
    if truth:
        _require_estimator(policy, "open_loop_error(truth=True)")
    for i in range(0, len(items), batch):
        x, _, actions, mask = batcher.inputs(items[i : i + batch])
        g = torch.Generator().manual_seed(seed * 7919 + i)
        given = batcher.target_states(items[i : i + batch]).to(x.state) if truth else None
        a = predict(
            policy.model, x, None, True, generator=g, token_target=given, sampler=policy.sampler
        )
        pred = policy.action_norm.denormalise(a.numpy())
        true = policy.action_norm.denormalise(actions.numpy())
        m = mask.numpy()
        e_all, c_all, e_first, c_first = _chunk_errors(pred, true, m)
        err_all, n_all = err_all + e_all, n_all + c_all
        err_first, n_first = err_first + e_first, n_first + c_first
    out = {
        "split": split,
        "truth": truth,
        "windows": len(items),
        "mae_rad": err_all / n_all,
        "mae_first4_rad": err_first / n_first,
        **({"first_step": first_step} if first_step else {}),
    }
    return out


def _episode_offsets(policy, task: str, seed: int, ticks: list[int]) -> dict[int, float]:
    out: dict[int, float] = {}

    def on_tick(k, env):
        if k + 1 in ticks:  # the state after tick k's action: time (k + 1) dt
            v = env.target_velocity()
            speed = float(np.linalg.norm(v[:2]))
            if speed > 1e-3:
                off = env.ee_position() - env.target_position()
                out[k + 1] = float(off[:2] @ (v[:2] / speed))

    run_episode(
        policy, task, seed, EvalConfig(max_seconds=(max(ticks) + 1) * CONTROL_DT), on_tick=on_tick
    )
    return out


def along_track(
    policy_folder: str | Path,
    tasks: list[str],
    pairs: int = 5,
    times: tuple[float, ...] = (0.8, 1.6),
) -> dict:
    """{time (s): {"errors": [[e_2k, e_2k+1], ...] (m), "r": Pearson r, "opposite": share of
    pairs with opposite signs}} over ``pairs`` seed pairs per task (evaluation seeds)."""

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the evaluator's trials: a small model beside the renderer
    try:
        return _along_track(load_any_policy(policy_folder), tasks, pairs, times)
    finally:
        torch.set_num_threads(threads)


def _along_track(policy, tasks, pairs, times) -> dict:
    ticks = [int(round(t / CONTROL_DT)) for t in times]
    errs = {k: [] for k in ticks}
    for task in tasks:
        for p in range(pairs):
            a = _episode_offsets(policy, task, EVAL_SEED_OFFSET + 2 * p, ticks)
            b = _episode_offsets(policy, task, EVAL_SEED_OFFSET + 2 * p + 1, ticks)
            for k in ticks:
                if k in a and k in b:
                    errs[k].append([a[k], b[k]])
    out = {}
    for t, k in zip(times, ticks, strict=True):
        e = np.asarray(errs[k]).reshape(-1, 2)
        r = float(np.corrcoef(e[:, 0], e[:, 1])[0, 1]) if len(e) > 2 else float("nan")
        out[str(t)] = {
            "errors": e.tolist(),
            "r": r,
            "opposite": float(np.mean(np.sign(e[:, 0]) != np.sign(e[:, 1]))) if len(e) else None,
            "mean_abs_cm": float(100 * np.abs(e).mean()) if len(e) else None,
        }
    return out


def noise_sensitivity(
    policy_folder: str | Path,
    sigmas: tuple[float, ...],
    tasks: list[str],
    trials: int,
    out: str | Path,
    *,
    name: str = "policy",
    workers: int | None = None,
    max_seconds: float | None = None,
) -> dict:
    """{sigma (rad, str): success block} under the synchronous protocol; trials kept in
    ``out`` (resumable)."""
    result = {}
    for s in sigmas:
        tag = f"{name}/noise/{s}"
        rows = evaluate(
            {tag: policy_folder},
            list(tasks),
            trials,
            EvalConfig(action_noise=float(s), max_seconds=max_seconds),
            out=Path(out),
            workers=workers,
            desc=f"noise {s}",
        )
        b = summarise(rows)[tag]
        result[str(s)] = {k: b[k] for k in ("successes", "trials", "sr", "sr_ci95", "ms")}
    return result


def grasp_timing(
    policy,
    tasks: list[str],
    seeds: int = 2,
    max_seconds: float = DIAGNOSTIC_SECONDS,
    *,
    truth: bool = False,
) -> dict:
    """Per trial (``seeds`` evaluation seeds per task, synchronous protocol, held-out
    instructions): success, the closest horizontal approach of the grip point to the target
    (cm), the time of its first closing (``MovingTargetEnv.close_events``: s, None if it never
    closes), the grip point's horizontal distance to the target then (cm) and the target's
    height relative to the grip point then (cm; the scripted expert's in ``expert_approach``);
    with medians.
    ``policy``: a policy or its folder. ``truth``: a policy with an estimator reads the true target
    state in its token instead of its estimate (``EstimateProbe(oracle=True)``): how its action
    expert closes on a right token. Each trial also has ``approach_cm``: the grip point's distance
    to the target (3-D, cm) at ``APPROACH_TIMES`` s (None past the episode's end), with medians in
    ``median_approach_cm`` (``expert_approach`` gives the scripted expert's)."""
    if isinstance(policy, (str, Path)):
        policy = load_any_policy(policy)
    probe = None
    if truth:
        _require_estimator(policy, "grasp_timing(truth=True)")
        probe = EstimateProbe(policy, target_norm_of(policy), oracle=True, noise=0.0, seed=1)
        probe.install()
    trials = []
    try:
        for task in tasks:
            for i in range(seeds):
                trials.append(_grasp_trial(policy, task, EVAL_SEED_OFFSET + i, max_seconds, probe))
    finally:
        if probe is not None:
            probe.remove()
    closed = [t for t in trials if t["close_s"] is not None]

    def med(key, rows):
        return float(np.median([r[key] for r in rows])) if rows else None

    return {
        "trials": trials,
        "successes": sum(t["success"] for t in trials),
        "closed": len(closed),
        "median_closest_cm": med("closest_cm", trials),
        "median_close_s": med("close_s", closed),
        "median_close_cm": med("close_cm", closed),
        "median_close_height_cm": med("close_height_cm", closed),
        "median_approach_cm": _approach_medians(trials),
    }


APPROACH_TIMES = (0.8, 1.2, 1.6)  # s: the approach's pace in ``grasp_timing``


def _approach_medians(trials: list[dict]) -> dict[str, float | None]:
    out = {}
    for key in (f"{t:.2f}" for t in APPROACH_TIMES):
        v = [r["approach_cm"][key] for r in trials if r["approach_cm"][key] is not None]
        out[key] = float(np.median(v)) if v else None
    return out


def _approach(dist3: list[float]) -> dict[str, float | None]:
    """Distances after every tick -> those at ``APPROACH_TIMES`` (the state after tick k is at
    time (k + 1) dt)."""
    out = {}
    for t in APPROACH_TIMES:
        k = int(round(t / CONTROL_DT)) - 1
        out[f"{t:.2f}"] = float(dist3[k]) if k < len(dist3) else None
    return out


CLOSE_TICKS = 200  # expert_approach looks this many ticks past the approach times for a closing


def expert_approach(tasks: list[str], seeds: int = 2, hold_start: float = 0.4) -> dict:
    """The scripted expert's pace on ``grasp_timing``'s trials (evaluation seeds, holding its
    start pose ``hold_start`` s first as hold200's demonstrations do): per trial the grip
    point's distance to the target at ``APPROACH_TIMES`` (cm) and the target's height relative
    to the grip point at its first closing (cm), with medians."""

    hold, n = int(round(hold_start / CONTROL_DT)), int(round(max(APPROACH_TIMES) / CONTROL_DT))
    trials = []
    for task in tasks:
        for i in range(seeds):
            seed = EVAL_SEED_OFFSET + i
            env = make_env(task, seed=seed, clock="frozen", cameras=(), instructions="held_out")
            try:
                obs = env.reset(seed)
                expert = ScriptedExpert(env)
                expert.reset()
                start, dist3 = np.r_[obs.state[:7], 1.0], []
                k = 0  # past the approach times, on to the first closing
                while k < n or not (env.close_events or k >= n + CLOSE_TICKS):
                    obs, info = env.step(start.copy() if k < hold else expert.act(obs))
                    rel = relative_target(env.privileged_state())
                    dist3.append(100 * float(np.linalg.norm(rel[:3])))
                    k += 1
                    if info.done:
                        break
                first = (env.close_events or [None])[0]
            finally:
                env.close()
            trials.append(
                {
                    "task": task,
                    "seed": seed,
                    "approach_cm": _approach(dist3),
                    "close_height_cm": None if first is None else 100 * first["height"],
                }
            )
    heights = [t["close_height_cm"] for t in trials if t["close_height_cm"] is not None]
    return {
        "trials": trials,
        "median_approach_cm": _approach_medians(trials),
        "median_close_height_cm": float(np.median(heights)) if heights else None,
    }


def _grasp_trial(policy, task: str, seed: int, max_seconds: float, probe=None) -> dict:
    """One trial of ``grasp_timing`` (``probe``, if any, is set to its environment)."""
    dist: list[float] = []  # after every tick: horizontal, then 3-D
    dist3: list[float] = []

    def on_tick(k, env):
        rel = relative_target(env.privileged_state())
        dist.append(100 * float(np.linalg.norm(rel[:2])))
        dist3.append(100 * float(np.linalg.norm(rel[:3])))

    def on_env(env):
        if probe is not None:
            probe.env = env

    cfg = EvalConfig(max_seconds=max_seconds)
    res, events = run_episode(policy, task, seed, cfg, on_env=on_env, on_tick=on_tick)
    first = (events or [None])[0]
    return {
        "task": task,
        "seed": seed,
        "success": bool(res["success"]),
        "closest_cm": float(min(dist)),
        "close_s": None if first is None else float(first["time"]),
        "close_cm": None if first is None else 100 * first["distance"],
        "close_height_cm": None if first is None else 100 * first["height"],
        "approach_cm": _approach(dist3),
    }


def _require_estimator(policy, what: str) -> None:
    """Refuse, naming ``what``, a policy without a target estimator (``ModelConfig.estimator``
    None, or a reference policy without a model)."""
    action = getattr(getattr(policy, "model", None), "action", None)
    if getattr(action, "target_estimator", None) is None:
        raise ValueError(
            f"{what} needs a policy with a target estimator (ModelConfig.estimator); this "
            "policy has none"
        )


def estimate_study(
    policy,
    tasks: list[str],
    seeds: int = 5,
    noises: tuple[float, ...] = (0.0,),
    *,
    target_norm: Normalizer | None = None,
    max_seconds: float = DIAGNOSTIC_SECONDS,
    partial: bool = False,
    near: float | None = None,
    visual_shift: str | None = None,
) -> dict:
    """The learned estimate of a policy with an estimator in closed loop against the truth, and its
    success with the estimate replaced by the truth (+ N(0, sigma^2) standardised, per ``noises``),
    on ``seeds`` evaluation seeds per task (synchronous protocol, held-out instructions; in scenes
    changed by ``visual_shift``: does a shift cost the estimate or the action expert?).

    Returns {"learned": block, "oracle": {sigma (str): block}}, with ``partial`` also
    {"partial": {"position": block, "velocity": block, "velocity_first": block}}: the estimate
    with the true position (its velocity kept), with the true velocity (its position kept), and
    with the true velocity at each episode's first query alone (at t = 0 no history exists yet),
    so the study tells which of the errors costs the grasps; with ``near`` = r (m) also
    {"near": {"within": block, "beyond": block}}: the truth in the token at the queries whose
    target lies within r of the grip point alone, and at those beyond it alone (which part of
    the approach the estimate's errors cost). A block has successes, trials, sr,
    and the estimate's errors as ``EstimateProbe.errors`` gives them (``error_std``,
    ``position_cm``, and per query time ``position_cm_by_time``, ``velocity_cm_s_by_time``,
    ``along_cm_by_time``)."""
    if isinstance(policy, (str, Path)):
        policy = load_any_policy(policy)
    _require_estimator(policy, "estimate_study")
    norm = target_norm or target_norm_of(policy)
    seeds_ = [EVAL_SEED_OFFSET + i for i in range(seeds)]

    def run(
        name: str, oracle: bool, noise: float, fields: tuple[int, ...] = (), queries=0, span=None
    ):
        seed = int(1000 * noise) + 1
        probe = EstimateProbe(
            policy,
            norm,
            oracle=oracle,
            noise=noise,
            seed=seed,
            truth_fields=fields,
            truth_queries=queries,
            truth_range=span,
        )
        wins, trials = run_with_probe(
            policy, probe, tasks, seeds_, max_seconds, visual_shift, desc=f"token {name}"
        )
        return {"successes": wins, "trials": trials, "sr": wins / max(trials, 1), **probe.errors()}

    out = {
        "learned": run("learned", False, 0.0),
        "oracle": {str(s): run(f"oracle {s}", True, s) for s in noises},
    }
    if partial:
        out["partial"] = {
            "position": run("true position", False, 0.0, (0, 1, 2)),
            "velocity": run("true velocity", False, 0.0, (3, 4, 5)),
            # each episode's first query alone (without Policy.hold_start: t = 0, no history yet)
            "velocity_first": run("true velocity first", False, 0.0, (3, 4, 5), 1),
        }
    if near is not None:
        out["near"] = {
            "within": run(f"truth within {near} m", False, 0.0, span=(0.0, near)),
            "beyond": run(f"truth beyond {near} m", False, 0.0, span=(near, float("inf"))),
        }
    return out
