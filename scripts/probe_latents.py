"""Which of DynamicWAM's latents localise the target? ``scripts/probe.py``'s conv regressor on
the windows a training run cached (``LatentBatcher(cache_dir=...)``):

- ``cond``: the condition latents, ``VAE([R_1..R_K, O_t])`` (for K = 4 two latent frames; the
  current image shares the second with three flow frames), what the video stream and the
  ``TargetEstimator`` read;
- ``frame``: the current frame's own latent (the first latent of the cached future clip);
- ``both``: the two stacked along channels.

Targets: the auxiliary fields (``AUX_TARGET_FIELDS``: the target relative to the grip point and
its velocity), from the recorded privileged state; one episode in eight is held out.

    python scripts/probe_latents.py --cache runs/levers/latent_cache/latents-....safetensors \\
        --data runs/levers/demos200_dagger1 --out results/probe_latents.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from probe import train_probe

from dwamlib.dataset import DemoDataset
from dwamlib.train.data import LatentStore, aux_target
from dwamlib.utils.io import atomic_write_json


def windows(store: LatentStore, ds: DemoDataset, limit: int):
    """(condition latents (N, C*Fc, h, w), frame latents (N, C, h, w), targets (N, 6), episode)"""
    cond, frame, y, ep, aux = [], [], [], [], {}
    # the cache's keys name episodes by digest (by index in files written before)
    index = {d: i for i, d in enumerate(ds.episode_digests())}
    for key in store.keys():
        if key[0] != "cond" or len(cond) >= limit:
            continue
        _, _, episode, t = key
        e = episode if isinstance(episode, int) else index.get(episode)
        if e is None or ("future", episode, t) not in store:
            continue
        if e not in aux:
            aux[e] = aux_target(ds.entries[e], ds[e][0].privileged)
        c = store.get(key)
        cond.append(c.reshape(-1, *c.shape[-2:]))
        frame.append(store.get(("future", episode, t))[:, 0])
        y.append(aux[e][t])
        ep.append(e)
    return torch.stack(cond), torch.stack(frame), torch.from_numpy(np.stack(y)), np.array(ep)


def fit(x, y, held, steps: int, seed: int = 0) -> dict:
    t0 = time.time()
    yva = y[held]
    p = train_probe(x[~held], y[~held], steps, seed)(x[held])
    return {
        "position_cm": float((p[:, :2] - yva[:, :2]).norm(dim=1).mean() * 100),
        "velocity_cm_s": float((p[:, 3:5] - yva[:, 3:5]).norm(dim=1).mean() * 100),
        "standardised_mse": float((((p - yva) / y[~held].std(0)) ** 2).mean()),
        "seconds": round(time.time() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cache", required=True, help="a latent cache file of a training run")
    ap.add_argument("--data", required=True, help="the dataset it was encoded from (train split)")
    ap.add_argument("--windows", type=int, default=12000)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    store, _ = LatentStore.load(args.cache)
    cond, frame, y, ep = windows(store, DemoDataset(args.data, "train"), args.windows)
    rng = np.random.default_rng(0)
    eps = np.unique(ep)
    held = np.isin(ep, rng.choice(eps, size=max(1, len(eps) // 8), replace=False))
    results = {"windows": len(y), "held_out": int(held.sum()), "steps": args.steps}
    for name, x in (("cond", cond), ("frame", frame), ("both", torch.cat([cond, frame], 1))):
        results[name] = fit(x, y, held, args.steps)
        print(name, json.dumps(results[name]), flush=True)
    if args.out:
        atomic_write_json(args.out, results)


if __name__ == "__main__":
    main()
