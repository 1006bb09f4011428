"""The generic trainer shared by every stage.

AdamW (weight decay 1e-3), gradient clipping at 1.0, linear warmup then cosine decay to a minimum
LR ratio, parameter groups with their own learning rates (video vs action), optional bf16
autocast, gradient accumulation, seeding, data parallelism over ``torch.distributed`` (gloo on
CPU, nccl on GPU; launched by ``torchrun``), a tqdm bar with the losses, a CSV log, atomic
checkpoints with keep-last-N and exact resumption, and an optional exponential moving average of
the trained weights (``TrainConfig.ema_decay``; the weights a run hands on are the average).

Determinism: the loss function receives the global step and draws its data and noise from
generators seeded by it, so an interrupted run resumed from its checkpoint takes exactly the same
steps as an uninterrupted one, and N processes sharing a global batch take the same steps as one.
Gradients are averaged over processes with ``all_reduce`` (what DDP does), so every rank holds the
same parameters.
"""

from __future__ import annotations

import csv
import io
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from dwamlib.model.checkpoint import CheckpointError
from dwamlib.train.schedules import lr_factor
from dwamlib.train.state import (
    CheckpointMismatch,
    checkpoints,
    latest_checkpoint,
    load_train_state,
    save_train_state,
)
from dwamlib.utils.io import atomic_write_json, atomic_write_text


class NonFiniteLossError(FloatingPointError):
    """The loss or the gradient became non-finite: the run stops before the weights are hit."""


@dataclass
class TrainConfig:
    steps: int = 200
    batch_size: int = 16  # global batch (split across processes)
    lr: float = 3e-4
    weight_decay: float = 1e-3
    grad_clip: float = 1.0
    warmup: int = 20
    min_lr_ratio: float = 0.1
    grad_accum: int = 1
    bf16: bool = False
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 100
    keep_last: int = 3
    progress: bool = True
    # > 0: keep an exponential moving average of the trained parameters (``ParameterEMA``, the
    # decay schedule of diffusers' EMAModel) and end the run with the average in the weights
    ema_decay: float = 0.0

    def __post_init__(self):
        for name in ("steps", "batch_size", "grad_accum", "ckpt_every", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name}={v!r} must be an integer >= 1")
        if self.lr <= 0 or not math.isfinite(self.lr):
            raise ValueError(f"TrainConfig.lr={self.lr!r} must be > 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"TrainConfig.min_lr_ratio={self.min_lr_ratio!r} must lie in [0, 1]")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_decay={self.ema_decay!r} must lie in [0, 1)")


class ParameterEMA(torch.nn.Module):
    """An exponential moving average of parameters, held as buffers (so a checkpoint carries it
    and a resumed run continues it exactly). Update ``n`` (counted from 1) uses the decay
    ``min(decay, n / (n + 9))`` (0 at the first: the average starts at the weights after one
    step), as ``diffusers.training_utils.EMAModel`` does without warmup; Polyak averaging of this
    kind is what diffusion policies sample from."""

    def __init__(self, params: list[torch.nn.Parameter], decay: float):
        super().__init__()
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ParameterEMA decay must lie in (0, 1), got {decay!r}")
        self.decay = decay
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        for i, p in enumerate(params):
            self.register_buffer(f"shadow_{i}", p.detach().clone())
        self._n = len(params)

    def shadows(self) -> list[torch.Tensor]:
        return [getattr(self, f"shadow_{i}") for i in range(self._n)]

    def current_decay(self) -> float:
        """The decay the next update uses."""
        n = int(self.updates) + 1
        return 0.0 if n <= 1 else min(self.decay, n / (n + 9))

    @torch.no_grad()
    def update(self, params: list[torch.nn.Parameter]) -> None:
        d = self.current_decay()
        for s, p in zip(self.shadows(), params, strict=True):
            s.lerp_(p.detach(), 1.0 - d)
        self.updates += 1

    @torch.no_grad()
    def copy_to(self, params: list[torch.nn.Parameter]) -> None:
        """Write the average into ``params``."""
        for s, p in zip(self.shadows(), params, strict=True):
            p.copy_(s)


def distributed() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside torchrun."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> tuple[int, int]:
    """Initialise the process group when launched by torchrun (gloo on CPU, nccl on GPU)."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    return distributed()


LossFn = Callable[[int, int, int, int], dict[str, torch.Tensor]]
"""loss_fn(step, micro, rank, world) -> {"loss": scalar, other logged terms...}."""


class Trainer:
    def __init__(
        self,
        run: str | Path,
        cfg: TrainConfig,
        modules: dict[str, torch.nn.Module],
        param_groups: list[dict],
        loss_fn: LossFn,
        meta: dict | None = None,
        on_step: Callable[[int, dict], None] | None = None,
    ):
        self.run, self.cfg = Path(run), cfg
        self.modules, self.loss_fn, self.on_step = modules, loss_fn, on_step
        self.meta = dict(meta or {})
        self.meta["train"] = asdict(cfg)
        groups = [g for g in param_groups if g["params"]]
        if not groups:
            raise ValueError("nothing to train: every parameter group is empty")
        for g in groups:
            g.setdefault("lr", cfg.lr)
            g["base_lr"] = g["lr"]
        self.params = [p for g in groups for p in g["params"]]
        self.optimizer = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ema = None
        if cfg.ema_decay > 0:  # checkpointed beside the modules; a run without it is another run
            self.ema = ParameterEMA(self.params, cfg.ema_decay)
            self.modules = {**self.modules, "ema": self.ema}
            self.meta["ema_decay"] = cfg.ema_decay
        self.step = 0
        self.history: list[dict] = []
        self.resumed_from: Path | None = None
        self.rank, self.world = distributed()

    # ----------------------------------------------------------------------------------------
    def _expect(self) -> dict:
        keys = (
            "stage",
            "model",
            "teacher",
            "fingerprint",
            "windows",
            "variant",
            "vae",
            "sample_pool",
        )
        # a checkpoint with an average and a run without one (or the reverse) are two runs
        return {k: self.meta[k] for k in keys if k in self.meta} | {
            "ema_decay": self.meta.get("ema_decay")
        }

    def resume(self) -> bool:
        """Continue from the run's newest intact checkpoint, if any. Returns whether it did.

        A damaged checkpoint (truncated or altered weights, unreadable metadata) is skipped with
        a warning and the previous one is used; one of another run is refused
        (``CheckpointMismatch`` names the differing key)."""
        newest = latest_checkpoint(self.run)
        candidates = checkpoints(self.run)
        if newest is not None and newest in candidates:  # the published one first
            candidates.remove(newest)
            candidates.insert(0, newest)
        damaged = []
        for folder in candidates:
            try:
                meta = load_train_state(folder, self.modules, self.optimizer, self._expect())
            except CheckpointMismatch:
                raise
            except (CheckpointError, ValueError, OSError, KeyError) as e:
                damaged.append(f"{folder.name} ({e})")
                warnings.warn(
                    f"{folder} is damaged ({e}); resuming from an older checkpoint",
                    stacklevel=2,
                )
                continue
            self.step = int(meta["step"])
            self.history = list(meta.get("history", []))
            self.resumed_from = folder
            return True
        if damaged:
            raise CheckpointError(
                f"every checkpoint of {self.run} is damaged: {'; '.join(damaged)}; delete "
                f"{self.run / 'checkpoints'} to train from the start"
            )
        return False

    def _trim_log(self, log_path: Path) -> None:
        """Drop the log rows written after the checkpoint the run resumed from (they will be
        written again), so that log.csv has each step once."""
        if not log_path.exists():
            return
        with open(log_path, newline="") as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if float(r.get("step", 0)) <= self.step]
        if len(keep) == len(rows) or not rows:
            return
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(keep)
        atomic_write_text(log_path, buf.getvalue())

    def save(self) -> Path:
        return save_train_state(
            self.run,
            self.step,
            self.modules,
            self.optimizer,
            {**self.meta, "history": self.history},
            self.cfg.keep_last,
        )

    def _set_lr(self) -> float:
        f = lr_factor(self.step, self.cfg.steps, self.cfg.warmup, self.cfg.min_lr_ratio)
        for g in self.optimizer.param_groups:
            g["lr"] = g["base_lr"] * f
        return f

    def _all_reduce(self) -> None:
        if self.world == 1:
            return
        for p in self.params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
            p.grad /= self.world

    def fit(self, resume: bool = True) -> list[dict]:
        """Train until ``cfg.steps``; returns the history of logged losses."""

        cfg = self.cfg
        if resume:
            self.resume()
        for m in self.modules.values():
            m.train()
        self.run.mkdir(parents=True, exist_ok=True)
        log_path = self.run / "log.csv"
        if self.rank == 0:
            self._trim_log(log_path)
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc=self.meta.get("stage", "train"),
            disable=not cfg.progress or self.rank != 0,
            unit="step",
        )
        while self.step < cfg.steps:
            lr_f = self._set_lr()
            self.optimizer.zero_grad(set_to_none=True)
            logged: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                with torch.autocast(
                    "cpu" if not torch.cuda.is_available() else "cuda",
                    dtype=torch.bfloat16,
                    enabled=cfg.bf16,
                ):
                    losses = self.loss_fn(self.step, micro, self.rank, self.world)
                (losses["loss"] / cfg.grad_accum).backward()
                for k, v in losses.items():
                    logged[k] = logged.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
            self._all_reduce()
            gnorm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
            bad = {k: v for k, v in logged.items() if not math.isfinite(v)}
            if bad or not math.isfinite(float(gnorm)):
                last = latest_checkpoint(self.run)
                raise NonFiniteLossError(
                    f"{self.meta.get('stage', 'training')}: non-finite "
                    f"{bad or {'grad_norm': float(gnorm)}} at step {self.step + 1}; the weights "
                    f"were not updated and nothing was saved past "
                    f"{last.name if last else 'the start'}. Check the data for NaN or inf "
                    "(DemoDataset validates every episode it loads) or lower the learning rate"
                )
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update(self.params)
            self.step += 1
            logged.update(
                step=self.step,
                lr=lr_f * self.optimizer.param_groups[0]["base_lr"],
                grad_norm=float(gnorm),
            )
            if self.on_step:
                self.on_step(self.step, logged)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                self.history.append(logged)
                if self.rank == 0:
                    new = not log_path.exists()
                    with open(log_path, "a", newline="") as f:
                        w = csv.DictWriter(f, fieldnames=sorted(logged))
                        if new:
                            w.writeheader()
                        w.writerow({k: logged[k] for k in sorted(logged)})
            bar.set_postfix(
                {k: f"{v:.4f}" for k, v in logged.items() if k not in ("step", "lr", "grad_norm")},
                refresh=False,
            )
            bar.update()
            if self.rank == 0 and (self.step % cfg.ckpt_every == 0 or self.step == cfg.steps):
                self.save()
        bar.close()
        if self.ema is not None:  # the checkpoints keep the raw weights; the run hands on the mean
            self.ema.copy_to(self.params)
        if self.rank == 0:
            atomic_write_json(self.run / "history.json", self.history)
        return self.history


def plot_history(history: list[dict], keys: list[str] | None = None, ax=None, title=None):
    """Loss curves from a trainer history (or several keys of it)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.2))
    keys = keys or [k for k in history[0] if k not in ("step", "lr", "grad_norm")]
    steps = [h["step"] for h in history]
    for k in keys:
        ax.plot(steps, [h[k] for h in history], label=k)
    ax.set_xlabel("step")
    ax.set_yscale("log")
    ax.legend()
    if title:
        ax.set_title(title)
    return ax
