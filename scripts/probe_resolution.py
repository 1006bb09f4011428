"""Does a finer view localise the target better? A probe of the estimator's view (issue 15).

The deployable policies estimate where the target is, relative to the grip point, and how it
moves from the head camera's 64 x 64 pixels (the current frame and the K past ones: the pixel
branch of ``TargetEstimator``); with the truth in place of that estimate the same action expert
grasps far more often, so the estimate is the gap. At 64 px a pixel spans about 1.5 cm of
table and the target moves 1-2 px over the history's span, so the view itself may be the limit.

This probe trains the same pixel branch from scratch, for the same steps, on the same
demonstrated states of a dataset, once on its recorded 64 px frames and once on the frames
re-rendered at a finer size from the recorded joint positions (``dwamlib.dataset.rerender``;
the branch of ``ModelConfig.aux_target_image_size``, which folds 2 x 2 cells of a 128 px frame
along channels, so its convolutions run on the same grid), and compares their errors on
held-out episodes: horizontal position (cm) and velocity (cm/s), overall, by time in the
episode and by the target's distance from the grip point.

    python scripts/probe_resolution.py --data runs/levers/hold200 --policy data/levers/L18 \
        --sizes 64 128 --out results/probe_resolution.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from dwamlib.dataset import DemoDataset
from dwamlib.dataset.rerender import rerender
from dwamlib.eval.diagnostics import target_norm_of
from dwamlib.fr3 import CONTROL_DT, relative_target
from dwamlib.model.dynamicwam import TargetEstimator
from dwamlib.motion.history import past_frames
from dwamlib.policy import Policy
from dwamlib.train.estimator import (
    EstimatorRecords,
    fit_target_estimator,
    held_out_episodes,
    no_latents,
)
from dwamlib.utils.io import atomic_write_json

NEAR_CM = 5.0
TIME_BINS = ((0.0, 1.2), (1.2, 2.0), (2.0, 99.0))


def pick_states(ds: DemoDataset, per_episode: int, first: int, seed: int, limit=None) -> list:
    """(episode, step, past starts, state, truth) of ``per_episode`` random states of each
    episode from step ``first`` on (the truth: ``relative_target``, m and m/s)."""
    rng, out = np.random.default_rng(seed), []
    for i in range(len(ds) if limit is None else min(limit, len(ds))):
        ep, em = ds[i]
        steps = np.arange(min(first, len(ep) - 1), len(ep))
        for t in sorted(rng.choice(steps, min(per_episode, len(steps)), replace=False)):
            t = int(t)
            starts = em.observation(t).intervals[:, 0].astype(int)
            out.append((i, t, starts, ep.state[t], relative_target(ep.privileged[t])))
    return out


def _frames(job):
    """The (1 + K) head frames of each state of one episode at ``size``, channel-stacked."""
    path, size, states, recorded = job
    from dwamlib.dataset import load_episode

    ep = load_episode(path)
    need = sorted({int(k) for _, t, starts, *_ in states for k in [t, *starts] if k >= 0})
    if recorded:
        frames = dict(zip(need, ep.images["head"][need], strict=True))
    else:
        frames = dict(zip(need, rerender(ep, "head", (size, size), need), strict=True))
    out = []
    for _, t, starts, *_ in states:
        seq = [frames[t], *past_frames(frames.__getitem__, starts, (size, size, 3))]
        out.append(np.concatenate([f.transpose(2, 0, 1) for f in seq]))
    return out


def records(ds, states, size, recorded_size, state_norm, aux_norm, cfg, workers):
    """The states' estimator records at ``size`` (recorded frames at the recorded size,
    re-rendered ones otherwise), in episode order."""
    by_ep: dict[int, list] = {}
    for s in states:
        by_ep.setdefault(s[0], []).append(s)
    paths = {i: ds.root / "episodes" / f"{ds.entries[i]['name']}.npz" for i in by_ep}
    jobs = [(paths[i], size, by_ep[i], size == recorded_size) for i in sorted(by_ep)]
    with get_context("spawn").Pool(workers) as pool:
        parts = pool.map(_frames, jobs, chunksize=8)
    image = torch.from_numpy(np.stack([f for p in parts for f in p]))
    order = [s for i in sorted(by_ep) for s in by_ep[i]]
    state = np.stack([s[3] for s in order])
    truth = np.stack([s[4] for s in order])
    return EstimatorRecords(
        no_latents(cfg, len(order)),
        None,
        torch.from_numpy(state_norm.normalise(state)).float(),
        torch.from_numpy(aux_norm.normalise(truth)).float(),
        torch.tensor([s[1] * CONTROL_DT for s in order], dtype=torch.float32),
        torch.tensor([s[0] for s in order], dtype=torch.long),
        image,
    )


def held_out_errors(est, recs: EstimatorRecords, aux_norm, share: float, seed: int) -> dict:
    val = held_out_episodes(recs.episode, share, torch.Generator().manual_seed(seed))
    idx = torch.nonzero(val)[:, 0]
    with torch.no_grad():
        pred = torch.cat(
            [
                est(r.cond, r.frame, r.state, r.pixels())
                for r in (recs[idx[i : i + 256]] for i in range(0, len(idx), 256))
            ]
        ).numpy()
    std, mean = np.asarray(aux_norm.std), np.asarray(aux_norm.mean)
    truth = recs.truth[idx].numpy()
    err = (pred - truth) * std
    pos = 100 * np.linalg.norm(err[:, :2], axis=1)
    vel = 100 * np.linalg.norm(err[:, 3:5], axis=1)
    dist = 100 * np.linalg.norm((truth * std + mean)[:, :2], axis=1)
    times = recs.time[idx].numpy()

    def summary(mask):
        return {
            "n": int(mask.sum()),
            "position_cm": float(np.median(pos[mask])),
            "position_cm_mean": float(pos[mask].mean()),
            "velocity_cm_s": float(np.median(vel[mask])),
            "velocity_cm_s_mean": float(vel[mask].mean()),
        }

    out = {"all": summary(np.ones(len(idx), bool))}
    for lo, hi in TIME_BINS:
        out[f"t {lo:.1f}-{hi:.1f} s"] = summary((times >= lo) & (times < hi))
    out[f"near (< {NEAR_CM:.0f} cm)"] = summary(dist < NEAR_CM)
    out[f"far (>= {NEAR_CM:.0f} cm)"] = summary(dist >= NEAR_CM)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--policy", required=True, help="a token policy with a pixel branch")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--per-episode", type=int, default=4)
    ap.add_argument("--first-step", type=int, default=8, help="states from this step on")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--held-out", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, help="the first LIMIT episodes alone (a smoke run)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    policy = Policy.load(args.policy)
    if not policy.cfg.aux_target_pixels:
        raise SystemExit(f"{args.policy} has no pixel branch in its target estimator")
    base = replace(policy.cfg, aux_target_latents=False, aux_target_frame=False)
    aux_norm = target_norm_of(policy)
    ds = DemoDataset(args.data, "train")
    recorded = int(ds.manifest.get("image_size", [64])[0])
    states = pick_states(ds, args.per_episode, args.first_step, args.seed, args.limit)
    print(f"{len(states)} states of {len(ds)} episodes", flush=True)
    out_path = Path(args.out)
    report = json.loads(out_path.read_text()) if out_path.exists() else {}
    report.update(data=args.data, policy=args.policy, states=len(states), steps=args.steps)
    report.setdefault("sizes", {})  # the sizes done before are kept: a rerun resumes
    for size in args.sizes:
        if str(size) in report["sizes"]:
            continue
        t0 = time.time()
        cfg = base if size == recorded else replace(base, aux_target_image_size=(size, size))
        recs = records(ds, states, size, recorded, policy.state_norm, aux_norm, cfg, args.workers)
        if size == recorded:  # as the policy's encoder builds its pixel branch's input
            i, t, starts, *_ = states[0]
            ep, _ = ds[i]
            past = past_frames(ep.images["head"].__getitem__, starts, ep.images["head"].shape[1:])
            want = policy.encoder.frame_image(ep.images["head"][t][None], past[None])
            got = recs[torch.tensor([0])].pixels()
            if not torch.allclose(got, want, atol=1 / 255):
                raise SystemExit("the probe's frames differ from the policy encoder's")
        t1 = time.time()
        torch.manual_seed(args.seed)
        est = TargetEstimator(cfg)
        fitted = fit_target_estimator(
            est,
            recs,
            steps=args.steps,
            batch=args.batch,
            held_out=args.held_out,
            seed=args.seed,
            shift=round(4 * size / 64),
        )
        errs = held_out_errors(est, recs, aux_norm, args.held_out, args.seed)
        report["sizes"][str(size)] = {
            "train_mse": fitted["train_mse"][1],
            "held_out_mse": fitted["held_out_mse"][1],
            "errors": errs,
            "render_s": round(t1 - t0, 1),
            "fit_s": round(time.time() - t1, 1),
            "parameters": sum(p.numel() for p in est.parameters()),
        }
        atomic_write_json(out_path, report)
        print(size, json.dumps(report["sizes"][str(size)]["errors"]["all"]), flush=True)


if __name__ == "__main__":
    main()
