"""Training the reference policies: chunked behaviour cloning with the project's ``Trainer``.

The loss is the mean squared error of the normalised 16-step chunk over its valid steps (the
same chunk, the same normalisation and the same data as DynamicWAM's action target); the
trainer gives AdamW, warmup and cosine decay, checkpoints and exact resumption. The image
reference augments with a random shift of up to ``shift_px`` pixels (DrQ), the same for both frames
of a sample. Every step of the demonstrations is a sample unless ``windows_per_episode`` limits
them to the fixed windows a DynamicWAM policy trained with ``--fixed-windows`` sees
(``fixed_window_steps``): the same data budget, to tell data from network.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dwamlib.baselines.data import StepArrays, load_steps
from dwamlib.baselines.policy import ReferenceNet, ReferencePolicy, frames_tensor
from dwamlib.baselines.registry import get_reference
from dwamlib.dataset.dataset import WindowSampler
from dwamlib.model.dynamicwam import masked_chunk_mean
from dwamlib.model.inputs import Normalizer
from dwamlib.train.trainer import TrainConfig, Trainer
from dwamlib.utils.augment import random_shift


def default_train_config(name: str, quick: bool = False) -> TrainConfig:
    """The recipe of each reference (quick: a few steps that check everything runs)."""
    image = get_reference(name).inputs == "image"
    if quick:
        return TrainConfig(steps=12, batch_size=16, lr=1e-3, warmup=2, ckpt_every=12)
    if image:  # the shipped bc_image row (8 min on 2 cores with 200 demos per task)
        return TrainConfig(steps=3000, batch_size=64, lr=1e-3, warmup=200, ckpt_every=500)
    return TrainConfig(steps=4000, batch_size=256, lr=1e-3, warmup=100, ckpt_every=1000)


def fixed_window_steps(
    steps: StepArrays, windows_per_episode: int, seed: int = 0, first_step: int = 0
) -> np.ndarray:
    """The flat step indices of the windows that ``WindowSampler(..., resample=False)`` draws
    for the same episodes (what a policy trained with ``--fixed-windows --windows k``,
    ``--first-step`` and ``seed`` sees), sorted."""

    if windows_per_episode < 1:
        raise ValueError(f"windows_per_episode must be at least 1, got {windows_per_episode}")
    starts, lengths = steps.episodes()
    sampler = WindowSampler(
        lengths, windows_per_episode, seed=seed, resample=False, first_step=first_step
    )
    return np.sort([starts[e] + s for e, s in sampler.epoch_items(0)])


def train_reference(
    name: str,
    data: str | Path,
    run: str | Path,
    cfg: TrainConfig | None = None,
    *,
    shift_px: int = 4,
    quick: bool = False,
    resume: bool = True,
    windows_per_episode: int | None = None,
    window_seed: int = 0,
    first_step: int = 0,
) -> ReferencePolicy:
    """Train reference ``name`` on the dataset ``data`` into ``run``; the policy is saved to
    ``run/policy`` (the evaluator's input). Resumes from ``run``'s last checkpoint. With
    ``windows_per_episode`` only the fixed windows of ``fixed_window_steps`` are samples; with
    ``first_step`` only the steps from that one of each episode on (past the start hold of
    ``collect --hold-start``, where a policy that watches first never queries). The
    normalisation still comes from every step, as a policy's does."""
    rcfg = get_reference(name)
    cfg = cfg or default_train_config(name, quick)
    run = Path(run)
    steps = load_steps(data, "train", rcfg.camera)
    state_norm = Normalizer.fit(steps.state)
    action_norm = Normalizer.fit(steps.action)
    priv_norm = None
    if rcfg.inputs == "state":
        priv_norm = Normalizer.fit(steps.privileged[:, rcfg.privileged_index])
    torch.manual_seed(cfg.seed)
    net = ReferenceNet(rcfg)
    policy = ReferencePolicy(net, state_norm, action_norm, priv_norm)
    if first_step < 0:
        raise ValueError(f"first_step must be >= 0, got {first_step}")
    pool = None
    if windows_per_episode is not None:
        pool = fixed_window_steps(steps, windows_per_episode, window_seed, first_step)
    elif first_step:
        # every step from first_step on (an episode's last where it is shorter)
        last = steps.episode_end - 1 - (np.arange(len(steps)) - steps.step)
        pool = np.flatnonzero(steps.step >= np.minimum(first_step, last))
    n = len(steps) if pool is None else len(pool)

    def loss_fn(step, micro, rank, world):
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step * 31 + micro)
        idx = torch.randint(0, n, (cfg.batch_size,), generator=g).numpy()
        if pool is not None:
            idx = pool[idx]
        vec = torch.from_numpy(
            policy.features(steps.state[idx], steps.task[idx], steps.privileged[idx])
        )
        frames = None
        if rcfg.camera is not None:
            pair = np.stack(
                [steps.images[steps.earlier(idx, rcfg.frame_gap)], steps.images[idx]], 1
            )
            frames = (
                random_shift(frames_tensor(pair), shift_px, g) if shift_px else frames_tensor(pair)
            )
        chunk, mask = steps.chunks(idx, rcfg.chunk)
        target = torch.from_numpy(action_norm.normalise(chunk))
        m = torch.from_numpy(mask).float()
        loss = masked_chunk_mean((net(vec, frames) - target).pow(2).mean(-1), m)
        return {"loss": loss}

    meta = dict(stage="reference", reference=rcfg.to_dict(), data=str(data), samples=n)
    # which steps are samples: a run resumed with other windows or another first step is refused
    meta["sample_pool"] = dict(
        windows_per_episode=windows_per_episode, window_seed=window_seed, first_step=first_step
    )
    net.train()
    Trainer(run, cfg, {"net": net}, [{"params": list(net.parameters())}], loss_fn, meta).fit(
        resume=resume
    )
    net.eval()
    train = {"steps": cfg.steps, "batch_size": cfg.batch_size, "samples": n}
    if windows_per_episode is not None:
        train["windows_per_episode"] = windows_per_episode
    if first_step:
        train["first_step"] = first_step
    policy.save(run / "policy", {"train": train})
    return ReferencePolicy.load(run / "policy")
