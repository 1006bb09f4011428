"""Does the frozen VAE keep where the target is? A probe of the perception path (issue 15).

The same small conv regressor is trained, for the same steps, to read the target's position
relative to the grip point (x, y, cm) and its velocity (vx, vy, cm/s) from

- ``pixels``: the head frame itself (64 x 64 x 3), the input of ``bc_image``;
- ``latents``: the frozen VAE's latents of that frame (16 x 8 x 8), what DynamicWAM's video
  tokens are made of;
- ``composite`` (with ``--views``): the latents of the multi-view composite frame.

Velocity needs two frames: the probe reads the frame at t and t - 4 (stacked along channels).
The validation error (cm, cm/s) on unseen episodes says whether the VAE throws away what the
policy needs to localise a 4 cm object (a head pixel is about 1.5 cm).

    python scripts/probe.py --data runs/levers/demos200 --policy data/levers/L18 \
        --out results/probe.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dwamlib.baselines.data import load_steps
from dwamlib.fr3 import relative_target
from dwamlib.model.inputs import _to_tensor, compose_views
from dwamlib.policy import Policy
from dwamlib.utils.io import atomic_write_json

GAP = 4
NEAR_CM = 5.0


def targets(steps, idx: np.ndarray) -> np.ndarray:
    """(N, 4) the target's (x, y) relative to the grip point (cm) and its (vx, vy) (cm/s)."""
    rel = relative_target(steps.privileged[idx])  # dx dy dz vx vy vz, m and m/s
    return (rel[:, [0, 1, 3, 4]] * 100.0).astype(np.float32)


def sample(steps, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(len(steps), size=min(n, len(steps)), replace=False))


@torch.no_grad()
def encode(vae, cfg, frames: np.ndarray, batch: int = 128) -> torch.Tensor:
    """(N, V, H, W, 3) uint8 -> the VAE latents of each frame alone (N, C, h, w)."""
    out = []
    for i in range(0, len(frames), batch):
        comp = compose_views(frames[i : i + batch], cfg)[:, None]
        out.append(vae.encode(_to_tensor(comp))[:, :, 0])
    return torch.cat(out)


def errors(pred: torch.Tensor, y: torch.Tensor) -> dict:
    """Mean position (cm) and velocity (cm/s) errors, over all samples and over the samples
    whose grip point is within 5 cm of the target (the final approach, where precision counts)."""
    e = (pred - y).abs()
    near = y[:, :2].norm(dim=1) < NEAR_CM
    return {
        "position_cm": float(e[:, :2].norm(dim=1).mean()),
        "velocity_cm_s": float(e[:, 2:].norm(dim=1).mean()),
        "near_position_cm": float(e[near, :2].norm(dim=1).mean()),
        "near_share": float(near.float().mean()),
    }


class Probe(nn.Module):
    def __init__(self, cin: int, size: int, outputs: int = 4):
        super().__init__()
        layers, c = [], cin
        while size > 8:  # pixels: stride-2 convs down to the latents' 8 x 8
            layers += [nn.Conv2d(c, 64, 3, 2, 1), nn.GELU()]
            c, size = 64, size // 2
        layers += [nn.Conv2d(c, 128, 3, 1, 1), nn.GELU(), nn.Conv2d(128, 128, 3, 1, 1), nn.GELU()]
        self.conv = nn.Sequential(*layers)
        self.head = nn.Sequential(
            nn.Flatten(), nn.LazyLinear(256), nn.GELU(), nn.Linear(256, outputs)
        )

    def forward(self, x):
        return self.head(self.conv(x))


def train_probe(xtr, ytr, steps: int, seed: int = 0):
    """A ``Probe`` trained on standardised inputs and targets: ``predict(x)`` in target units."""
    torch.manual_seed(seed)
    mu, sd = xtr.mean((0, 2, 3), keepdim=True), xtr.std((0, 2, 3), keepdim=True) + 1e-6
    ym, ys = ytr.mean(0), ytr.std(0) + 1e-6
    net = Probe(xtr.shape[1], xtr.shape[-1], ytr.shape[1])
    net(xtr[:2])
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3, total_steps=steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(xtr), (64,), generator=g)
        loss = ((net((xtr[i] - mu) / sd) - (ytr[i] - ym) / ys) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()

    @torch.no_grad()
    def predict(x):
        return torch.cat([net((x[j : j + 256] - mu) / sd) for j in range(0, len(x), 256)]) * ys + ym

    return predict


def fit(name, xtr, ytr, xva, yva, steps: int, seed: int = 0) -> dict:
    t0 = time.time()
    predict = train_probe(xtr, ytr, steps, seed)
    out = {
        "train": errors(predict(xtr[:1500]), ytr[:1500]),
        "validation": errors(predict(xva), yva),
    }
    out["seconds"] = round(time.time() - t0, 1)
    print(name, json.dumps(out), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--policy", required=True, help="a DynamicWAM policy folder (its frozen VAE)")
    ap.add_argument("--views", default=None, help="also probe this layout's composite latents")
    ap.add_argument("--train", type=int, default=4000)
    ap.add_argument("--validation", type=int, default=1500)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--out", default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = Policy.load(args.policy)
    vae, cfg = policy.vae, policy.cfg
    cams = ["head"] + ([c for c in args.views.split(",") if c != "head"] if args.views else [])
    tr, va = load_steps(args.data, "train", cams), load_steps(args.data, "validation", cams)
    itr, iva = sample(tr, args.train, 0), sample(va, args.validation, 1)
    ytr, yva = torch.from_numpy(targets(tr, itr)), torch.from_numpy(targets(va, iva))

    def frames(steps, idx):
        now, before = steps.images[idx], steps.images[steps.earlier(idx, GAP)]
        return now, before

    results = {"samples": {"train": len(itr), "validation": len(iva)}, "steps": args.steps}
    # what a probe that sees nothing gets
    results["mean"] = {"validation": errors(ytr.mean(0).expand_as(yva), yva)}
    print("mean", json.dumps(results["mean"]), flush=True)
    (ntr, btr), (nva, bva) = frames(tr, itr), frames(va, iva)

    def pix(now, before):
        x = np.concatenate([now, before], -1).astype(np.float32) / 255.0
        return torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()

    results["pixels"] = fit("pixels", pix(ntr, btr), ytr, pix(nva, bva), yva, args.steps)
    t0 = time.time()
    lat = [encode(vae, cfg, f[:, None]) for f in (ntr, btr, nva, bva)]
    print(f"encoded {sum(map(len, lat))} frames in {time.time() - t0:.0f} s", flush=True)
    results["latents"] = fit(
        "latents",
        torch.cat(lat[:2], 1),
        ytr,
        torch.cat(lat[2:], 1),
        yva,
        args.steps,
    )
    if len(cams) > 1:
        mcfg = cfg.with_views(tuple(cams))

        def views(steps, idx):
            return np.stack([steps.views[c][idx] for c in cams], axis=1)

        ctr, cva = encode(vae, mcfg, views(tr, itr)), encode(vae, mcfg, views(va, iva))
        btr_l = encode(vae, mcfg, views(tr, tr.earlier(itr, GAP)))
        bva_l = encode(vae, mcfg, views(va, va.earlier(iva, GAP)))
        results["composite"] = fit(
            "composite " + ",".join(cams),
            torch.cat([ctr, btr_l], 1),
            ytr,
            torch.cat([cva, bva_l], 1),
            yva,
            args.steps,
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out, results)


if __name__ == "__main__":
    main()
