"""``python -m dwamlib deploy``: a trained policy on the MuJoCo robot, in real time.

    python -m dwamlib deploy --checkpoint runs/tiny/full_s3/policy --task tt_cube \\
        --execution rtc_paper --viewer

``--execution`` is one of ``dwamlib.rtc.EXECUTIONS`` (sync, realcore, blend, rtc_hard, rtc,
rtc_paper, rtc_fallback) and ``--execution-horizon`` its s (request the next chunk with H - s
actions left).
``--clock wall`` (default) runs ``RealCore`` on the wall clock with the policy in its own process;
``--clock sim`` runs the same execution logic on the simulator's clock (``simulate_execution``),
with ``--latency`` injecting an inference latency (s). A live line shows the latency, the queue
depth and the idle ticks; a summary is printed (and written with ``--out``) at the end.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from dwamlib.deploy import RealCore, simulate_execution
from dwamlib.policy import Policy
from dwamlib.rtc import RTCConfig, check_execution
from dwamlib.sim import MujocoRobot, make_env
from dwamlib.utils.io import atomic_write_json
from dwamlib.viz.viewer import SimViewer


def _status(k: int, ex, dt: float, latency_ms: float | None, chunks: int) -> str:
    lat = "-" if latency_ms is None else f"{latency_ms:5.0f} ms"
    return (
        f"t {k * dt:5.2f} s | latency {lat} | queue {len(ex.queue):2d} | "
        f"idle ticks {ex.queue.idle_ticks:3d} | chunks {chunks:3d}"
    )


def deploy(
    checkpoint: str | Path,
    task: str,
    *,
    execution: str = "rtc",
    execution_horizon: int | None = None,
    seconds: float = 15.0,
    seed: int = 0,
    clock: str = "wall",
    latency: float | None = None,
    viewer: bool = False,
    port: int = 8080,
    out: str | Path | None = None,
    live: bool = True,
) -> dict:
    check_execution(execution)
    if clock not in ("wall", "sim"):
        raise ValueError(f"clock must be 'wall' or 'sim', got {clock!r}")
    if latency is not None and clock == "wall":
        raise ValueError("--latency injects a latency on the simulator's clock: use --clock sim")
    if out is not None:  # refuse a bad --out now, not after the whole episode has run
        out = Path(out)
        if out.is_dir():
            raise IsADirectoryError(
                f"--out {out} is a folder: give a file for the summary, e.g. {out / 'deploy.json'}"
            )
        if out.parent.exists() and not out.parent.is_dir():
            raise NotADirectoryError(f"--out {out}: {out.parent} is not a folder")
        out.parent.mkdir(parents=True, exist_ok=True)
    ckpt = Path(checkpoint)
    if not (ckpt / "weights.safetensors").exists():
        raise FileNotFoundError(
            f"{ckpt} is not a policy folder (no weights.safetensors); train one with "
            "`python -m dwamlib train --pipeline ...` (it writes <run>/<variant>_s3/policy)"
        )
    policy = Policy.load(ckpt)
    env = make_env(
        task, seed=seed, clock="realtime", cameras=policy.cameras, image_size=policy.image_size
    )
    kw = {} if execution_horizon is None else {"execution_horizon": execution_horizon}
    rtc = RTCConfig.for_execution(execution, horizon=policy.cfg.chunk, **kw)
    view = None
    if viewer:
        env.reset(seed)
        view = SimViewer(env.model, port=port)
        print(f"viewer at {view.url}", file=sys.stderr)

    def draw(k, ex, chunk, flow):
        if view is None:
            return
        view.follow(env)
        if chunk is not None and k % 2 == 0:
            view.show_chunk(env.data.qpos.copy(), chunk[:, :7])
        if flow is not None and k % 4 == 0:
            view.show_flow(flow)
        if k % 2 == 0:
            view.show_status(
                f"**{execution}** · queue {len(ex.queue)} · idle ticks {ex.queue.idle_ticks}"
            )

    def line(text):
        if live:
            print("\r" + text, end="", file=sys.stderr, flush=True)

    def on_tick(k, ex, trace):  # both runners call it after every control tick
        last = trace.chunks[-1] if trace.chunks else None
        lat = None if last is None else last["latency"] * 1e3
        line(_status(k, ex, trace.dt, lat, len(trace.chunks)))
        draw(k, ex, None if last is None else last["chunk"], trace.flow)

    try:
        if clock == "wall":
            robot = MujocoRobot(env, seed)

            core = RealCore(
                policy, robot, robot.instruction, execution=execution, rtc=rtc, on_tick=on_tick
            )
            summary = core.run(seconds)
        else:
            summary, _ = simulate_execution(
                policy,
                env,
                execution=execution,
                rtc=rtc,
                latency=latency,
                seed=seed,
                max_seconds=seconds,
                on_tick=on_tick,
            )
    finally:
        if live:
            print(file=sys.stderr)
        if view is not None:
            view.stop()
        env.close()
    summary.update(
        task=task,
        execution=execution,
        clock=clock,
        seed=seed,
        checkpoint=str(ckpt),
        injected_latency=latency,
        rtc=rtc.to_dict(),
    )
    if out is not None:  # strict JSON: an undefined number (no chunk boundary, ...) is null
        atomic_write_json(out, _strict(summary))
    return summary


def _strict(obj):
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_strict(v) for v in obj]
    return obj


def print_summary(summary: dict) -> None:
    keys = (
        "success",
        "manipulation_score",
        "failure_reason",
        "ticks",
        "idle_ticks",
        "queries",
        "latency_ms",
        "latency_p95_ms",
        "gap_ms",
        "timing_offset_ms",
        "boundary_jerk",
        "switch_gap",
        "jerk",
        "late_ticks",
        "timeouts",
        "refused_chunks",
        "stale_chunks",
        "compute_ms",
        "clipped_position",
        "clipped_velocity",
    )
    for k in keys:
        if k in summary:
            v = summary[k]
            v = f"{v:.2f}" if isinstance(v, float) and np.isfinite(v) else v
            print(f"{k:>18}  {v}")
