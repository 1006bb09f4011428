"""The target estimator's own fit: on the demonstrations, then on rounds of the policy's own
rollouts (a deviation from the paper; docs/levers.md).

A policy with a target estimator (``ModelConfig.estimator``) estimates where the target is
relative to its grip point and how it moves from the current frame and its motion channels.
The estimate is accurate on the demonstrated states and drifts once the policy's own actions
leave them. The standard remedy is DAgger, and for the estimator it is cheap: the simulator
knows the true target state of every state the policy visits, and the policy computes the
estimator's inputs at every query anyway. ``dwamlib.rollout.estimator_rollouts`` lets the policy
drive (synchronous protocol, seeds of its own, not the evaluation's) and keeps each query's
estimator inputs with the truth; ``fit`` trains the estimator alone on them, the rest of the
policy untouched::

    recs, report = estimator_rollouts(policy, TASKS, seeds=range(20000, 20040))
    fit(policy, EstimatorRecords.cat([demo, recs]), steps=3000)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load, save
from tqdm.auto import tqdm

from dwamlib.dataset import make_batch
from dwamlib.fr3 import CONTROL_DT
from dwamlib.model.dynamicwam import kinematic_input
from dwamlib.model.inputs import Normalizer
from dwamlib.utils.augment import random_shift
from dwamlib.utils.io import atomic_write_bytes

# a record whose truth lies this many standard deviations out in any field is a physics glitch,
# not a state to learn: a target flung by a contact (one rollout of the flow_only recipe threw its
# target at 7 m/s, 265 standard deviations; the largest of full's 3,050 rollout records is 17).
# One such record squared dominates every batch it is drawn into and wrecked that round's fit
# (held-out MSE 0.32 -> 1.11); the fit leaves such records out and counts them
GLITCH_STD = 50.0
# seeds of estimator rollouts: apart from the demonstrations' (50000..), the evaluation's
# (10000..) and the validation's (11000..)
ESTIMATOR_SEED_OFFSET = 20000


@dataclass
class EstimatorRecords:
    """Estimator inputs of visited states with their truth: truth (N, 6) standardised, time
    (N,) s, episode (N,) an index per rollout (for held-out splits by episode), image
    (N, 3 (1 + K'), H, W) uint8 (the observation frame and the history frames the estimator
    reads), kinematics (N, K (12 + 2)) or None (the descriptors as ``kinematic_input`` gives
    them, for an estimator that reads them: ``ModelConfig.estimator_kinematics``)."""

    truth: torch.Tensor
    time: torch.Tensor
    episode: torch.Tensor
    image: torch.Tensor
    kinematics: torch.Tensor | None = None

    FIELDS = ("truth", "time", "episode", "image", "kinematics")
    OPTIONAL = ("kinematics",)

    def __len__(self) -> int:
        return self.truth.shape[0]

    def __getitem__(self, idx) -> EstimatorRecords:
        return EstimatorRecords(
            *(None if (v := getattr(self, k)) is None else v[idx] for k in self.FIELDS)
        )

    def for_estimator(self, cfg) -> EstimatorRecords:
        """The records as ``cfg``'s estimator reads them, refused where they hold another
        estimator's inputs (another number of history frames, descriptors missing)."""
        reads = bool(cfg.estimator_kinematics)
        if reads and self.kinematics is None:
            raise ValueError(
                "the estimator reads the kinematic descriptors (ModelConfig.estimator_kinematics); "
                "the records carry none: records of another estimator's inputs"
            )
        out = self if reads else replace(self, kinematics=None)
        want = 3 * (1 + cfg.estimator_history_frames)  # the current frame and the history's
        if out.image.shape[1] != want:
            raise ValueError(
                f"the records hold frames of {out.image.shape[1]} channels, the estimator "
                f"reads {want} (history frames: {cfg.estimator_history}): records of another "
                "estimator's inputs"
            )
        return out

    def pixels(self, shift_px: int = 0, generator: torch.Generator | None = None) -> torch.Tensor:
        """The observation frames in [0, 1] as the estimator reads them; with ``shift_px``, each
        shifted by up to that many pixels (``random_shift``, drawn from ``generator``) while
        still uint8: the same values, less to copy."""
        img = random_shift(self.image, shift_px, generator) if shift_px else self.image
        return img.float() / 255.0

    @classmethod
    def join(cls, parts: Sequence[EstimatorRecords]) -> EstimatorRecords:
        """The parts' records one after the other, episode indices as they are."""
        if not parts:
            raise ValueError("nothing to concatenate")
        for what in cls.OPTIONAL:
            if len({getattr(p, what) is None for p in parts}) > 1:
                raise ValueError(f"some records carry the {what} and some do not")
        return cls(
            *(
                None if getattr(parts[0], k) is None else torch.cat([getattr(p, k) for p in parts])
                for k in cls.FIELDS
            )
        )

    @classmethod
    def cat(cls, parts: Sequence[EstimatorRecords]) -> EstimatorRecords:
        """Records of several collections; episode indices are renumbered to stay distinct."""
        offset, renumbered = 0, []
        for p in parts:
            renumbered.append(replace(p, episode=p.episode + offset))
            offset += int(p.episode.max()) + 1 if len(p) else 0
        return cls.join(renumbered)

    def save(self, path: str | Path) -> Path:
        tensors = {k: v.contiguous() for k in self.FIELDS if (v := getattr(self, k)) is not None}
        return atomic_write_bytes(path, save(tensors))

    @classmethod
    def load(cls, path: str | Path) -> EstimatorRecords:
        """Records saved by ``save`` (files of older estimators carry inputs no longer read,
        which are left)."""

        t = load(Path(path).read_bytes())
        missing = set(cls.FIELDS) - set(cls.OPTIONAL) - set(t)
        if missing:
            raise ValueError(f"{path} is not a file of estimator records (lacks {sorted(missing)})")
        return cls(*(t.get(k) for k in cls.FIELDS))


def frame_bytes(image: torch.Tensor) -> torch.Tensor:
    """Observation frames in [0, 1] as the records keep them: uint8 (``pixels`` undoes it)."""
    return (255 * image).round().to(torch.uint8)


def from_batcher(batcher, items=None, *, batch: int = 64, progress: bool = True):
    """Estimator records of a training set's windows (``LatentBatcher``; by default its fixed
    windows, all of them): the demonstrated states beside the on-policy ones, so a fit on few
    rollouts does not forget them. They come straight from the episodes, no VAE runs, so any
    number of states is cheap (``items=batcher.stream.sampler.every_step(stride)``: every
    demonstrated state, not a few windows). The frames go into one preallocated uint8 tensor
    (tens of thousands of states fit in memory: each is (3 (1 + K), H, W) bytes)."""

    cfg, enc = batcher.cfg, batcher.encoder()
    if cfg.estimator is None:
        raise ValueError("the batcher's configuration has no target estimator (estimator None)")
    if items is None:
        items = batcher.stream.global_items(0, batcher.stream.per_epoch)
    if not len(items):
        raise ValueError("no windows to take records of (items is empty)")
    n, image, kin = len(items), None, []
    for i in tqdm(range(0, n, batch), desc="demonstrated states", disable=not progress):
        chunk = items[i : i + batch]
        b = make_batch(batcher.ds, chunk, batcher.batch_cfg)
        img = enc.frame_image(b["images"], b["past_rgb"], b["flow_rgb"])
        if image is None:
            image = torch.empty((n, *img.shape[1:]), dtype=torch.uint8)
        image[i : i + len(chunk)] = frame_bytes(img)
        if cfg.estimator_kinematics:
            iv, av = b["interval_valid"], b["acceleration_valid"]
            kin.append(raw_kinematics(enc, b["features"], iv, av))
    return EstimatorRecords(
        batcher.target_states(items).float(),
        torch.tensor([t * CONTROL_DT for _, t in items], dtype=torch.float32),
        torch.tensor([e for e, _ in items], dtype=torch.long),
        image,
        torch.cat(kin) if kin else None,
    )


def raw_kinematics(enc, features, interval_valid, acceleration_valid) -> torch.Tensor:
    """``kinematic_input`` of raw descriptors (B, K, 12) with their masks (B, K), standardised
    by the encoder's descriptor statistics as a query's are."""
    feats = enc.descriptor_stats.standardise(features, interval_valid, acceleration_valid)
    return kinematic_input(
        torch.as_tensor(feats, dtype=torch.float32),
        torch.as_tensor(np.asarray(interval_valid)),
        torch.as_tensor(np.asarray(acceleration_valid)),
    )


def target_norm_of(policy) -> Normalizer:
    """The normaliser of a policy's target estimate (``meta["target_norm"]``)."""
    d = policy.meta.get("target_norm")
    if d is None:
        raise ValueError(
            "the policy does not record its target normaliser (meta['target_norm']): pass "
            "target_norm= (e.g. LatentBatcher(...).target_norm after target_states())"
        )
    return Normalizer.from_dict(d)


def held_out_episodes(episode: torch.Tensor, share: float, generator: torch.Generator):
    """A mask (N,) over records tagged by ``episode`` (N,) that holds out a random ``share`` of
    the episodes whole (drawn from ``generator``): a held-out split by episode."""
    episodes = torch.unique(episode)
    order = episodes[torch.randperm(len(episodes), generator=generator)]
    return torch.isin(episode, order[: int(round(share * len(episodes)))])


def _residuals(est, recs: EstimatorRecords, idx: torch.Tensor, batch: int = 256) -> torch.Tensor:
    """The estimate minus the truth, (len(idx), 6) standardised, over the records ``idx``
    (indexed a batch at a time: the records are not copied)."""
    with torch.no_grad():
        err = [
            est(r.pixels(), r.kinematics) - r.truth
            for r in (recs[idx[i : i + batch]] for i in range(0, len(idx), batch))
        ]
    return torch.cat(err) if err else recs.truth[:0]


def _mse(est, recs: EstimatorRecords, idx: torch.Tensor, batch: int = 256) -> float:
    """The estimate's mean squared error over the records ``idx``."""
    err = _residuals(est, recs, idx, batch)
    return float(err.pow(2).mean(-1).mean()) if len(err) else float("nan")


def record_errors(policy, recs: EstimatorRecords, batch: int = 256) -> dict:
    """``policy``'s estimate against the truth of ``recs`` (read as its estimator
    reads them, ``for_estimator``), in physical units: the mean distance of the position (cm)
    and of the velocity (cm/s), and each velocity axis's root mean square (cm/s), the
    standardisation undone with the policy's ``meta["target_norm"]``."""
    est = policy.model.action.target_estimator
    if est is None:
        raise ValueError("the policy has no target estimator (ModelConfig.estimator)")
    if not len(recs):
        raise ValueError("no records to score the estimate on")
    recs, std = recs.for_estimator(policy.cfg), torch.as_tensor(target_norm_of(policy).std)
    was = est.training
    est.eval()
    err = _residuals(est, recs, torch.arange(len(recs)), batch)
    est.train(was)
    err = err.double() * std.double() * 100.0  # cm and cm/s
    return {
        "records": len(recs),
        "position_cm": float(err[:, :3].norm(dim=1).mean()),
        "velocity_cm_s": float(err[:, 3:].norm(dim=1).mean()),
        "velocity_rms_cm_s": err[:, 3:].pow(2).mean(0).sqrt().tolist(),
    }


def fit(policy, records: EstimatorRecords, **kw) -> dict:
    """Train ``policy``'s estimator alone on ``records`` (``fit_target_estimator`` and its
    keywords: ``steps``, ``batch``, ``lr``, ``held_out``, ``seed``, ``shift_px``, ``progress``);
    the policy is changed in place."""
    est = policy.model.action.target_estimator
    if est is None:
        raise ValueError("the policy has no target estimator (ModelConfig.estimator)")
    return fit_target_estimator(est, records, **kw)


def fit_target_estimator(
    est,
    records: EstimatorRecords,
    *,
    steps: int = 1500,
    batch: int = 64,
    lr: float = 1e-3,
    held_out: float = 0.1,
    seed: int = 0,
    shift_px: int = 4,
    progress: bool = True,
) -> dict:
    """Train a ``TargetEstimator`` (a policy's, ``fit``) with AdamW on the MSE to the
    standardised truth of ``records``, keeping the episodes of a ``held_out`` share aside. The
    frames are augmented by random shifts of up to ``shift_px`` pixels (the target and the grip
    point move together in the frame). Records whose truth lies beyond ``GLITCH_STD`` in any
    field (a flung target) are left out of the fit and of its errors. Returns
    {"train_mse": [before, after], "held_out_mse": [before, after], "glitches": records left out,
    "losses"}."""
    if not len(records):
        raise ValueError("no records to fit the estimator on")
    params = list(est.parameters())
    g = torch.Generator().manual_seed(seed)
    val_mask = held_out_episodes(records.episode, held_out, g)
    glitch = records.truth.abs().amax(1) > GLITCH_STD
    train = torch.nonzero(~val_mask & ~glitch)[:, 0]
    val = torch.nonzero(val_mask & ~glitch)[:, 0]
    if not len(train):
        raise ValueError(
            f"no records to fit the estimator on: all {len(records)} training records lie beyond "
            f"GLITCH_STD = {GLITCH_STD} standard deviations"
        )
    before = (_mse(est, records, train), _mse(est, records, val))
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    losses = []
    est.train()
    for _ in tqdm(range(steps), desc="estimator", disable=not progress):
        idx = torch.randint(len(train), (min(batch, len(train)),), generator=g)
        r = records[train[idx]]
        loss = (est(r.pixels(shift_px, g), r.kinematics) - r.truth).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    est.eval()
    return {
        "train_mse": [before[0], _mse(est, records, train)],
        "held_out_mse": [before[1], _mse(est, records, val)],
        "glitches": int(glitch.sum()),
        "losses": losses,
    }
