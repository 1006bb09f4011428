"""A small dataset, VAE and batcher for the training notebooks (05, 06), made on demand."""

from __future__ import annotations

from pathlib import Path

from dwamlib.dataset import CollectConfig, DemoDataset, collect
from dwamlib.model.config import get_preset
from dwamlib.train import stages
from dwamlib.train.data import LatentBatcher
from dwamlib.train.trainer import TrainConfig


def small_setup(root: str | Path, quick: bool, tasks: list[str] | None = None):
    """Collect (or reuse) demonstrations under ``root/demos``, train (or reuse) the VAE under
    ``root/vae``; returns (dataset, vae, batcher)."""
    root = Path(root)
    tasks = tasks or (
        ["line_cube", "tt_cube"]
        if quick
        else ["line_cube", "tt_cube", "complex_tennis", "line_rat"]
    )
    collect(
        tasks,
        3 if quick else 12,
        root / "demos",
        cfg=CollectConfig(image_size=(64, 64)),
        workers=2,
        progress=not quick,
    )
    ds = DemoDataset(root / "demos", "train")
    if (root / "vae" / "final").exists():
        vae = stages.load_vae(root / "vae")
    else:
        steps = 30 if quick else 400
        vae = stages.train_vae(
            ds,
            root / "vae",
            TrainConfig(
                steps=steps, batch_size=8, lr=2e-3, warmup=5, ckpt_every=steps, progress=not quick
            ),
        )
    return ds, vae, LatentBatcher(ds, vae, get_preset().config())
