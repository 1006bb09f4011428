"""The execution ablation: synchronous vs RealCore vs RealCore + RTC on the same policy.

The paper's "Effect of Real-Time Execution Components" (its real-world Table: 37.50 / 42.08 /
46.67 SR). Here every episode runs with ``simulate_execution`` under the simulator's realtime
clock (the world moves while the policy thinks) with a measured or an injected latency, on seeds
disjoint from the training seeds and held-out instructions. Rows: successes / trials with the
Wilson 95 % interval, manipulation score, idle ticks, the perception-execution gap, the timing
offset and the chunk-boundary jerk.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dwamlib.utils.io import atomic_write_json
from dwamlib.utils.stats import wilson_interval

EVAL_SEED_OFFSET = 10_000  # far from collection seeds (0..episodes-1 per task)
_POLICIES: dict = {}  # per worker process: each loads the policy once


def _episode(args) -> dict:
    folder, task, seed, execution, latency, max_seconds = args
    from dwamlib.deploy.core import simulate_execution
    from dwamlib.policy import Policy
    from dwamlib.sim import make_env

    torch.set_num_threads(1)
    if folder not in _POLICIES:
        _POLICIES[folder] = Policy.load(folder)
    policy = _POLICIES[folder]
    env = make_env(
        task, seed=seed, clock="realtime", cameras=(policy.camera,), instructions="held_out"
    )
    out, _ = simulate_execution(
        policy,
        env,
        execution=execution,
        latency=latency,
        seed=seed,
        max_seconds=max_seconds,
        generator=torch.Generator().manual_seed(seed),
    )
    env.close()
    out.update(task=task, seed=seed, execution=execution)
    return out


def summarise(rows: list[dict]) -> dict:
    """Per execution mode: successes, trials, sr (%), sr_ci95 (%), ms and the mean metrics."""
    out = {}
    for mode in dict.fromkeys(r["execution"] for r in rows):
        rs = [r for r in rows if r["execution"] == mode]
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, n)

        def mean(key, rs=rs):
            v = [r[key] for r in rs if r.get(key) is not None and np.isfinite(r[key])]
            return float(np.mean(v)) if v else float("nan")

        out[mode] = {
            "successes": k,
            "trials": n,
            "sr": 100.0 * k / n,
            "sr_ci95": [100.0 * lo, 100.0 * hi],
            "ms": mean("manipulation_score"),
            **{
                key: mean(key)
                for key in (
                    "idle_ticks",
                    "latency_ms",
                    "gap_ms",
                    "timing_offset_ms",
                    "boundary_jerk",
                    "jerk",
                )
            },
        }
    return out


def execution_ablation(
    policy_folder: str | Path,
    tasks: list[str],
    seeds: int = 5,
    *,
    latency: float | None = None,
    executions: tuple[str, ...] = ("sync", "realcore", "rtc"),
    max_seconds: float | None = None,
    workers: int | None = None,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Run every (task, seed, execution) episode; returns {"rows": [...], "execution": summary}.

    ``latency`` None: each query's measured wall time (one thread per worker); a number: that
    latency injected for every query. ``out``: results written there as JSON (atomically).
    """
    from dwamlib.dataset.collect import _pool_context

    jobs = [
        (str(policy_folder), t, EVAL_SEED_OFFSET + s, e, latency, max_seconds)
        for t in tasks
        for s in range(seeds)
        for e in executions
    ]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    bar = tqdm(total=len(jobs), desc="execution ablation", unit="episode", disable=not progress)
    rows = []
    if workers <= 1:
        for j in jobs:
            rows.append(_episode(j))
            bar.update()
    else:
        with _pool_context().Pool(workers) as pool:
            for r in pool.imap_unordered(_episode, jobs):
                rows.append(r)
                bar.update()
    bar.close()
    rows.sort(key=lambda r: (r["task"], r["seed"], executions.index(r["execution"])))
    result = {
        "policy": str(policy_folder),
        "latency": "measured" if latency is None else latency,
        "tasks": list(tasks),
        "seeds": seeds,
        "execution": summarise(rows),
        "rows": rows,
    }
    if out is not None:
        atomic_write_json(Path(out), result)
    return result


def markdown_table(summary: dict) -> str:
    names = {"sync": "synchronous", "realcore": "RealCore only", "rtc": "RealCore + RTC"}
    lines = [
        "| execution | SR % [95% CI] | trials | MS | idle ticks | gap ms | offset ms | "
        "boundary jerk |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode, r in summary.items():
        lo, hi = r["sr_ci95"]
        lines.append(
            f"| {names.get(mode, mode)} | {r['sr']:.1f} [{lo:.1f}, {hi:.1f}] | {r['trials']} | "
            f"{r['ms']:.1f} | {r['idle_ticks']:.1f} | {r['gap_ms']:.0f} | "
            f"{r['timing_offset_ms']:.0f} | {r['boundary_jerk']:.0f} |"
        )
    return "\n".join(lines)
