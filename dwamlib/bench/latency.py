"""``python -m dwamlib bench latency``: per-query latency of the policy, broken down.

For the tiny preset on the CPU: the streaming motion pipeline (one new interval per query when
the policy is queried every 4 steps), VAE encoding of the condition video, the text encoder (cached
after the first query) and the 10-step denoising, cached (full video forwards at steps {0, 1} only)
and uncached (a full joint forward at every step). The paper reports about 550 ms -> 173.7 ms
(3.2x) on an RTX 5090. With a CUDA device, the same for the paper's configuration in bf16
(predictor only, random weights: latency does not depend on the values).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from dwamlib.bench.gpu import query_latency, random_inputs
from dwamlib.deploy.executor import measure_guided_cost
from dwamlib.model import CausalVideoVAE, DynamicWAM, ModelConfig
from dwamlib.model.inputs import Normalizer
from dwamlib.model.sampling import SamplerConfig
from dwamlib.motion import DescriptorStats
from dwamlib.motion.synthetic import constant_velocity
from dwamlib.policy import Policy
from dwamlib.rtc import RTCConfig


def _tiny_policy():
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    return Policy(
        DynamicWAM(cfg),
        CausalVideoVAE(cfg.vae),
        descriptor_stats=DescriptorStats(np.zeros(12), np.ones(12)),
        state_norm=Normalizer.identity(8),
        action_norm=Normalizer.identity(8),
    )


def _summary(xs) -> str:
    a = np.asarray(xs)
    return f"{a.mean():8.2f} ms (p50 {np.median(a):.2f}, p95 {np.percentile(a, 95):.2f})"


def paper_cpu_forwards() -> dict:
    """One full joint forward and one action-only (cached) forward of the paper configuration
    in float32 on the CPU, and the 10-step ratio they imply: 10 F / (2 F + 8 A)."""

    cfg = ModelConfig.paper()
    torch.manual_seed(0)
    model = DynamicWAM(cfg).eval()
    x = random_inputs(cfg, "cpu", torch.float32)
    z = torch.randn(1, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
    a, s = torch.randn(1, cfg.chunk, cfg.action_size), torch.full((1,), 0.5)
    with torch.no_grad():
        ctx = model.action.context(x)
        t0 = time.perf_counter()
        out = model(x, z, s, a, s, return_kv=True, action_context=ctx)
        full = time.perf_counter() - t0
        t0 = time.perf_counter()
        model(x, None, None, a, s, cached_kv=out.video_kv, action_context=ctx)
        act = time.perf_counter() - t0
    n, k = SamplerConfig().sampling_steps, SamplerConfig().cached_video_steps  # the paper's
    ratio = n * full / (k * full + (n - k) * act)
    print(
        f"paper configuration, float32 on the CPU ({torch.get_num_threads()} threads): full "
        f"joint forward {full:.2f} s, action-only forward {act:.3f} s -> 10-step ratio "
        f"{ratio:.2f}x"
    )
    return {"full_forward_s": full, "action_forward_s": act, "implied_ratio": ratio}


def run(
    queries: int = 200, quick: bool = False, threads: int | None = None, paper_cpu: bool = False
) -> dict:
    if quick:
        queries = 5
    if threads:
        torch.set_num_threads(threads)
    pol = _tiny_policy()
    seq = constant_velocity(4 * queries + 24, (0.3, 0.1), object_size=30, seed=0)
    hist = pol.new_history()
    instruction = "pick up the cube on the conveyor belt"
    parts = {k: [] for k in ("motion", "vae", "text", "denoise", "total", "uncached")}
    state = np.zeros(8, np.float32)
    for t in range(len(seq.frames)):
        t0 = time.perf_counter()
        hist.push(seq.frames[t], seq.timestamps[t])
        push_ms = 1e3 * (time.perf_counter() - t0)
        if t < 20 or t % 4:
            continue
        pol({"head": seq.frames[t]}, state, hist, instruction)
        tm = pol.timing
        for k in ("motion", "vae", "text", "denoise", "total"):
            parts[k].append(getattr(tm, k) + (push_ms if k in ("motion", "total") else 0.0))
        if len(parts["total"]) >= queries:
            break
    # uncached: the same query with a full joint forward at every denoising step
    x = pol.encoder.observation(seq.frames[-1], state, hist.observation(), instruction)
    cached = []
    for _ in range(max(3, queries // 4)):
        t0 = time.perf_counter()
        pol.model.predict(x, video_every_step=True, sampler=pol.sampler)
        parts["uncached"].append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        pol.model.predict(x, sampler=pol.sampler)
        cached.append(1e3 * (time.perf_counter() - t0))
    ratio = float(np.mean(parts["uncached"]) / np.mean(cached))
    res = {k: float(np.mean(v[1:] if k == "text" and len(v) > 1 else v)) for k, v in parts.items()}
    res["cache_speedup"] = ratio
    res["queries"] = len(parts["total"])
    res["threads"] = torch.get_num_threads()
    print(
        f"tiny preset on the CPU ({res['threads']} threads), {res['queries']} queries, "
        f"10 denoising steps:"
    )
    print(f"  motion (push + streaming history)  {_summary(parts['motion'])}")
    print(f"  VAE encoding of [R_1..R_4, O_t]    {_summary(parts['vae'])}")
    print(f"  text (cached after the first)      {_summary(parts['text'][1:] or parts['text'])}")
    print(f"  denoising, cached                  {_summary(parts['denoise'])}")
    print(f"  total per query                    {_summary(parts['total'])}")
    print(f"  denoising, uncached (full forward every step) {_summary(parts['uncached'])}")
    print(f"  uncached / cached = {ratio:.2f}x   (paper: 550 -> 173.7 ms, 3.2x)")

    res["guided_cost"] = measure_guided_cost(pol, repeats=3 if quick else 10)
    sg = RTCConfig.for_execution("rtc_sg", horizon=pol.cfg.chunk)
    res["guided_cost_identity"] = measure_guided_cost(pol, sg, repeats=3 if quick else 10)
    print(
        f"  a guided (RTC) query / an unguided one = {res['guided_cost']:.2f}x with the "
        f"vector-Jacobian product, {res['guided_cost_identity']:.2f}x stop-gradient (rtc_sg; "
        "RealCore's in-runtime latency: bench deploy)"
    )
    if paper_cpu:
        res["paper_cpu"] = paper_cpu_forwards()
    if torch.cuda.is_available():
        res["paper_bf16"] = _paper_gpu(quick)
    return res


def _paper_gpu(quick: bool) -> dict:  # pragma: no cover - needs a GPU
    """The paper configuration's bf16 query on the GPU (``bench gpu``'s measurement)."""

    out = query_latency(ModelConfig.paper(), torch.device("cuda"), repeats=3 if quick else 20)
    print(
        f"paper configuration, bf16, {torch.cuda.get_device_name()}: cached "
        f"{out['cached_ms']:.1f} ms, uncached {out['uncached_ms']:.1f} ms "
        f"({out['uncached_over_cached']:.2f}x), peak memory {out['peak_memory_gib']:.1f} GiB"
    )
    return out
