"""``python -m dwamlib bench deploy``: what real-time chunking buys, and what the runtime costs.

1. The cost of a guided (RTC) query relative to an unguided one, the policy alone.
2. On the simulator's clock at the paper's 173.7 ms (a guided query pays that ratio on top):
   per execution, the *switch gap* (how far each new chunk's first executed action lies from the
   old plan's action for the same step, rad) and the chunk-boundary jerk, against RealCore
   (naive switching). Targets: switch gap <= 0.25x, boundary jerk <= 0.7x RealCore's.
3. ``RealCore`` on the wall clock: the query's compute time inside the runtime (the policy in its
   own process beside the 20 Hz loop) against the same policy alone with the same PyTorch threads.
   Target: <= 1.2x.

The policy is the shipped ``data/policies/full`` where it exists (else an untrained one: the
numbers then say little about smoothness, nothing about skill).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from dwamlib.deploy import RealCore, measure_guided_cost, simulate_execution
from dwamlib.deploy.executor import probe_observation
from dwamlib.deploy.inference import default_threads
from dwamlib.policy import Policy
from dwamlib.rtc import RTCConfig
from dwamlib.sim import MujocoRobot, make_env

PAPER_LATENCY = 0.1737
# (label, execution, RTCConfig overrides, pay the guided cost): the rows, then two diagnostics
ROWS = (
    ("realcore", "realcore", {}, True),
    ("blend", "blend", {}, True),
    ("rtc_hard", "rtc_hard", {}, True),
    ("rtc", "rtc", {}, True),
    ("rtc_paper", "rtc_paper", {}, True),
    ("rtc_sg", "rtc_sg", {}, True),
    ("rtc, no VJP cost", "rtc", {}, False),
    ("rtc, beta 100", "rtc", {"max_guidance_weight": 100.0}, True),
)


def _policy():
    shipped = Path(__file__).resolve().parents[2] / "data" / "policies" / "full"
    if (shipped / "weights.safetensors").exists():
        return Policy.load(shipped), str(shipped)
    return Policy.untrained(seed=0), "untrained"


def _alone(policy, queries: int) -> float:
    images, state, motion = probe_observation(policy)
    out = []
    for i in range(queries + 1):
        t0 = time.perf_counter()
        policy.query(images, state, motion, "pick up the object")
        if i:
            out.append(time.perf_counter() - t0)
    return float(np.median(out))


def run(quick: bool = False, tasks: tuple[str, ...] | None = None, seeds: int = 2) -> dict:
    tasks = tasks or (("line_cube",) if quick else ("line_cube", "tt_cube", "complex_cube_a"))
    seeds = 1 if quick else seeds
    seconds = 3.0 if quick else 6.0
    # the simulated robot's software renderer (llvmpipe) on one thread: it stands for a camera,
    # which costs the runtime's cores nothing (set before the first GL context)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    policy, name = _policy()
    print(f"policy: {name}")
    threads = default_threads()
    torch.set_num_threads(threads)
    repeats = 3 if quick else 10
    cost = measure_guided_cost(policy, repeats=repeats)
    sg_rtc = RTCConfig.for_execution("rtc_sg", horizon=policy.cfg.chunk)
    sg_cost = measure_guided_cost(policy, sg_rtc, repeats=repeats)
    print(
        f"1. guided / unguided query cost, alone, {threads} thread(s): {cost:.2f}x with the "
        f"vector-Jacobian product, {sg_cost:.2f}x with the stop-gradient guidance (rtc_sg)"
    )

    res = {}
    rows = ROWS[:1] + ROWS[3:6] if quick else ROWS
    for label, e, over, pay in rows:
        rtc = RTCConfig.for_execution(e, horizon=policy.cfg.chunk, **over)
        gaps, jerks = [], []
        for task in tasks:
            for i in range(seeds):
                env = make_env(
                    task,
                    seed=10_000 + i,
                    clock="realtime",
                    cameras=policy.cameras,
                    image_size=policy.image_size,
                )
                out, _ = simulate_execution(
                    policy,
                    env,
                    execution=e,
                    rtc=rtc,
                    latency=PAPER_LATENCY,
                    guided_cost=(sg_cost if rtc.guidance == "identity" else cost) if pay else 1.0,
                    seed=10_000 + i,
                    max_seconds=seconds,
                    generator=torch.Generator().manual_seed(i),
                )
                env.close()
                gaps.append(out["switch_gap"])
                jerks.append(out["boundary_jerk"])
        res[label] = {
            "switch_gap": float(np.nanmean(gaps)),
            "boundary_jerk": float(np.nanmean(jerks)),
        }
    base = res["realcore"]
    print(
        f"2. simulated clock, {PAPER_LATENCY * 1e3:.1f} ms ({len(tasks)} tasks x {seeds} seeds, "
        f"{seconds:.0f} s each)"
    )
    print(
        f"{'execution':>10} {'switch gap rad':>15} {'ratio':>6} {'boundary jerk':>14} {'ratio':>6}"
    )
    for e, r in res.items():
        r["switch_gap_ratio"] = r["switch_gap"] / base["switch_gap"]
        r["boundary_jerk_ratio"] = r["boundary_jerk"] / base["boundary_jerk"]
        print(
            f"{e:>18} {r['switch_gap']:15.4f} {r['switch_gap_ratio']:6.2f} "
            f"{r['boundary_jerk']:14.0f} {r['boundary_jerk_ratio']:6.2f}"
        )
    print("   targets: switch gap <= 0.25x, boundary jerk <= 0.7x RealCore's")

    print(
        f"3. RealCore on the wall clock ({threads} inference thread(s)); alone = the same policy "
        "and threads in this process, timed just before and just after each run"
    )
    runs = []
    for rep in range(1 if quick else 3):
        before = _alone(policy, 5 if quick else 20)
        robot = MujocoRobot(
            make_env(
                tasks[0],
                seed=10_000 + rep,
                clock="realtime",
                cameras=policy.cameras,
                image_size=policy.image_size,
            )
        )
        core = RealCore(
            policy, robot, robot.instruction, execution="realcore", seed=rep, threads=threads
        )
        out = core.run(3.0 if quick else 8.0)
        robot.close()
        alone = (before + _alone(policy, 5 if quick else 20)) / 2
        plain = [c for c in core.trace.chunks if c.get("kind") == "plain"]
        inside = float(np.median([c["compute"] for c in plain]))
        rtt = float(np.median([c["latency"] for c in plain]))
        runs.append(dict(inside=inside, rtt=rtt, alone=alone, ratio=inside / alone))
        print(
            f"   run {rep + 1}: an unguided query computes in {1e3 * inside:.1f} ms inside the "
            f"runtime (round trip {1e3 * rtt:.1f} ms) vs {1e3 * alone:.1f} ms alone: "
            f"{inside / alone:.2f}x; idle ticks {out['idle_ticks']} of {out['ticks']}"
        )
    ratio = float(np.median([r["ratio"] for r in runs]))
    inside = float(np.median([r["inside"] for r in runs]))
    rtt = float(np.median([r["rtt"] for r in runs]))
    alone = float(np.median([r["alone"] for r in runs]))
    print(f"   median ratio {ratio:.2f}x (target <= 1.2x)")
    return {
        "policy": name,
        "guided_cost": cost,
        "guided_cost_identity": sg_cost,
        "simulated": res,
        "realcore": {
            "runs": runs,
            "compute_ms": 1e3 * inside,
            "round_trip_ms": 1e3 * rtt,
            "alone_ms": 1e3 * alone,
            "ratio": ratio,
            "threads": threads,
        },
    }
