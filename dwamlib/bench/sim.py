"""``python -m dwamlib bench sim``: simulator speed and the scripted expert's success table.

Speed (one process): physics steps per second, rendered frames per second of one 64x64 cheap
camera, and the real-time factor of a full control loop with two cameras at dataset resolution.
Success: the expert on every task over N seeds (default 50), with Wilson 95 % intervals.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
from tqdm.auto import tqdm

from dwamlib.sim import TASKS, make_env
from dwamlib.sim.expert import ScriptedExpert
from dwamlib.sim.robot import HOME_Q
from dwamlib.utils.stats import wilson_interval


def speed(task: str = "tt_cube", steps: int = 200, image_size=(64, 64)) -> dict:
    import mujoco

    action = np.r_[HOME_Q, 1.0]
    env = make_env(task, cameras=(), image_size=image_size)
    env.reset(0)
    t0 = time.perf_counter()
    for _ in range(steps * 5):
        mujoco.mj_step(env.model, env.data)
    physics = steps * 5 / (time.perf_counter() - t0)
    env.reset(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.render("head")
    render_fps = steps / (time.perf_counter() - t0)
    env.reset(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    blind = steps * 0.05 / (time.perf_counter() - t0)
    env = make_env(task, cameras=("head", "side"), image_size=image_size)
    env.reset(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    rtf = steps * 0.05 / (time.perf_counter() - t0)
    return dict(
        physics_steps_per_s=physics,
        render_fps=render_fps,
        realtime_factor_no_camera=blind,
        realtime_factor_two_cameras=rtf,
        image_size=list(image_size),
    )


def _expert_job(job) -> tuple[str, int, bool, str | None, float, float]:
    task, seed = job

    env = _ENVS.get(task)
    if env is None:
        env = _ENVS[task] = make_env(task, cameras=())
    expert = ScriptedExpert(env)
    env.reset(seed)
    expert.reset()
    while True:
        _, info = env.step(expert.act())
        if info.done:
            return task, seed, info.success, info.failure_reason, info.manipulation_score, env.time


_ENVS: dict = {}


def expert_table(
    tasks: list[str] | None = None,
    seeds: int = 50,
    workers: int = 2,
    seed_offset: int = 0,
    progress: bool = True,
) -> dict:
    tasks = tasks or list(TASKS)
    jobs = [(t, s) for t in tasks for s in range(seed_offset, seed_offset + seeds)]
    results = []
    with mp.get_context("fork").Pool(workers) as pool:
        for r in tqdm(
            pool.imap_unordered(_expert_job, jobs, chunksize=4),
            total=len(jobs),
            desc="expert",
            unit="episode",
            disable=not progress,
        ):
            results.append(r)
    table = {}
    for t in tasks:
        rs = [r for r in results if r[0] == t]
        k = sum(r[2] for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        reasons: dict[str, int] = {}
        for r in rs:
            if not r[2]:
                reasons[r[3]] = reasons.get(r[3], 0) + 1
        table[t] = dict(
            successes=k,
            trials=len(rs),
            sr=k / len(rs),
            sr_ci95=[lo, hi],
            ms=float(np.mean([r[4] for r in rs])),
            mean_time_s=float(np.mean([r[5] for r in rs])),
            failures=reasons,
        )
    return table


def run(seeds: int = 50, quick: bool = False) -> dict:
    if quick:
        seeds = 2
    s = speed(steps=40 if quick else 200)
    print("simulator speed, one process (FR3 + hand, dt 2 ms, 20 Hz control):")
    print(f"  physics: {s['physics_steps_per_s']:.0f} steps/s")
    print(f"  rendering: {s['render_fps']:.0f} frames/s (one 64x64 camera, cheap geometry)")
    print(f"  control loop without cameras: {s['realtime_factor_no_camera']:.1f}x real time")
    print(
        f"  control loop with head + side cameras at 64x64: "
        f"{s['realtime_factor_two_cameras']:.1f}x real time"
    )
    table = expert_table(list(TASKS), seeds=seeds)
    print(f"\nscripted expert, {seeds} seeds per task:")
    print("| task | level | SR | 95% CI | MS | mean time (s) | failures |")
    print("|---|---|---|---|---|---|---|")
    for t, r in table.items():
        lo, hi = r["sr_ci95"]
        print(
            f"| {t} | {TASKS[t].level} | {r['successes']}/{r['trials']} = {100 * r['sr']:.0f}% "
            f"| [{100 * lo:.0f}, {100 * hi:.0f}] | {r['ms']:.1f} | {r['mean_time_s']:.1f} "
            f"| {r['failures'] or ''} |"
        )
    return dict(speed=s, expert=table)
