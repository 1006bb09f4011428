"""``python -m dwamlib bench train``: samples/s of every training stage (tiny preset, CPU).

Each stage runs a few warm-up steps (which also fill the latent cache), then ``steps`` timed
steps at batch 16; the peak resident memory of the process is read after each stage. Stage 3 is
also timed with two gloo processes sharing the same global batch (``torch.distributed``).
"""

from __future__ import annotations

import os
import resource
import socket
import tempfile
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dwamlib.model import DynamicWAM, ModelConfig
from dwamlib.model.dynamicwam import VideoExpert
from dwamlib.train import stages
from dwamlib.train.data import LatentBatcher
from dwamlib.train.trainer import TrainConfig
from dwamlib.train.workbench import small_setup


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _time_stage(fn, steps: int, batch: int) -> float:
    t0 = time.perf_counter()
    fn(steps)
    return steps * batch / (time.perf_counter() - t0)


def _cfg(steps, batch, lr=1e-3):
    return TrainConfig(
        steps=steps,
        batch_size=batch,
        lr=lr,
        warmup=1,
        ckpt_every=10**6,
        log_every=10**6,
        progress=False,
    )


def _stage3_worker(rank, world, port, root, steps, batch, out):
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world
    )
    _, _, batcher = small_setup(root, quick=True)
    model = stages.build_policy_model(ModelConfig.tiny(), _video_state(), None)
    warm = _cfg(3, batch)
    stages.train_policy(
        batcher, f"{root}/ddp_warm_{rank}", warm, variant="full", stage=3, model=model
    )
    dist.barrier()
    t0 = time.perf_counter()
    stages.train_policy(
        batcher, f"{root}/ddp_{rank}", _cfg(steps, batch), variant="full", stage=3, model=model
    )
    dist.barrier()
    if rank == 0:
        with open(out, "w") as f:
            f.write(str(steps * batch / (time.perf_counter() - t0)))
    dist.destroy_process_group()


def _video_state():
    torch.manual_seed(0)
    return DynamicWAM(ModelConfig.tiny()).video.state_dict()


def _measure(root: str, steps: int, batch: int, quick: bool) -> dict:
    ds, vae, batcher = small_setup(root, quick=True)
    res = {}

    def vae_fn(n):
        stages.train_vae(ds, f"{root}/vae_b{n}", _cfg(n, batch))

    def teacher_fn(n):
        stages.train_teacher(batcher, f"{root}/teacher_b{n}", _cfg(n, batch))

    teacher = VideoExpert(ModelConfig.teacher_tiny())

    def distill_fn(n):
        stages.distill(batcher, teacher, f"{root}/distill_b{n}", _cfg(n, batch), pca_windows=32)

    def policy_fn(stage):
        def f(n):
            model = stages.build_policy_model(ModelConfig.tiny(), _video_state(), None)
            stages.train_policy(
                batcher,
                f"{root}/s{stage}_b{n}_{time.time_ns()}",
                _cfg(n, batch),
                variant="full",
                stage=stage,
                model=model,
            )

        return f

    for name, fn in (
        ("vae", vae_fn),
        ("teacher", teacher_fn),
        ("distill", distill_fn),
        ("stage2", policy_fn(2)),
        ("stage3", policy_fn(3)),
    ):
        fn(2)  # warm-up: latent cache, text cache, allocator
        res[name] = {"samples_per_s": _time_stage(fn, steps, batch), "peak_mib": _peak_mib()}
    # Stage 3 on the recipe's fixed windows: a cold cache (the frozen VAE encodes each step's
    # new windows, batched) and a warm one (every window's latents precomputed)

    fixed = dict(windows_per_episode=2, resample_windows=False)
    for name, warm in (("stage3_cold_cache", False), ("stage3_warm_cache", True)):
        b = LatentBatcher(ds, vae, batcher.cfg, **fixed)
        if warm:
            b.precompute(progress=False)
        model = stages.build_policy_model(ModelConfig.tiny(), _video_state(), None)
        t0 = time.perf_counter()
        stages.train_policy(
            b, f"{root}/{name}", _cfg(steps, batch), variant="full", stage=3, model=model
        )
        res[name] = {"samples_per_s": steps * batch / (time.perf_counter() - t0)}
    if not quick:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        out = os.path.join(root, "ddp.txt")
        ctx = mp.get_context("spawn")
        procs = [
            ctx.Process(target=_stage3_worker, args=(r, 2, port, root, steps, batch, out))
            for r in range(2)
        ]
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        if os.path.exists(out):
            res["stage3_two_processes"] = {"samples_per_s": float(open(out).read())}
    return res


def run(steps: int = 20, batch: int = 16, quick: bool = False) -> dict:
    """Time every training stage (and Stage 3 in two processes unless ``quick``) in a scratch
    folder that is removed afterwards; prints and returns samples/s and peak memory."""
    if quick:
        steps, batch = 3, 4
    with tempfile.TemporaryDirectory(prefix="dwam_bench_train_") as root:
        res = _measure(root, steps, batch, quick)
    print(
        f"training throughput, tiny preset, batch {batch}, {steps} timed steps, "
        f"{torch.get_num_threads()} threads:"
    )
    print("| stage | samples/s | peak memory (MiB) |\n|---|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v['samples_per_s']:.1f} | {v.get('peak_mib', float('nan')):.0f} |")
    cold, warm = res["stage3_cold_cache"], res["stage3_warm_cache"]
    print(
        f"Stage 3 on fixed windows: {warm['samples_per_s'] / batch:.2f} steps/s with the latents "
        f"precomputed, {cold['samples_per_s'] / batch:.2f} while encoding "
        f"({warm['samples_per_s'] / cold['samples_per_s']:.1f}x)"
    )
    return res
