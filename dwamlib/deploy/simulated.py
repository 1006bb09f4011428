"""The execution logic on a simulator's clock (``simulate_execution``): deterministic, for
evaluation, with a measured or injected latency per query; a guided query's injected latency is
scaled by its measured cost relative to an unguided one (``measure_guided_cost``)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from dwamlib.deploy.executor import (
    ChunkExecutor,
    Trace,
    deliver,
    execution_metrics,
    hold_ticks,
    measure_guided_cost,
    record,
)
from dwamlib.deploy.robot import SafetyLayer
from dwamlib.fr3 import CONTROL_DT
from dwamlib.rtc import (
    JOINS,
    RTCConfig,
    check_execution,
)


def sim_observation(policy, frame, env) -> tuple[dict[str, np.ndarray], dict]:
    """What a query of ``policy`` is handed in a simulator ``env``: the frames of its cameras
    (``frame(camera)``: the frame already rendered or a fresh render) and, for a reference policy
    that declares ``needs_privileged``, the simulator's true target state as ``privileged=``."""
    images = {c: frame(c) for c in policy.cameras}
    privileged = getattr(policy, "needs_privileged", False)  # the reference policies' ceiling
    return images, ({"privileged": env.privileged_state()} if privileged else {})


def simulate_execution(
    policy,
    env,
    *,
    execution: str = "rtc",
    rtc: RTCConfig | None = None,
    latency: float | None = None,
    guided_cost: float | None = None,
    seed: int | None = None,
    max_seconds: float | None = None,
    generator=None,
    on_tick: Callable | None = None,
    action_noise: float = 0.0,
    hold_start: float | None = None,
    command_filter: bool = False,
) -> tuple[dict, Trace]:
    """One episode with the world advancing on the simulator's clock while the policy thinks.

    ``latency`` (s) is injected for every unguided query; a guided query is injected
    ``latency * guided_cost`` (default: ``measure_guided_cost(policy)`` on this machine), so RTC
    pays for its vector-Jacobian product. None uses each query's measured wall time. The delay d
    of every query is known exactly from the start. Under ``env.clock == "frozen"`` the world does
    not move while the robot holds, so with ``execution="sync"`` and ``latency=0`` this is
    DOMINO's synchronous protocol. ``action_noise`` (rad) adds N(0, action_noise) to every
    executed joint target (seeded by ``seed``): how precise a policy must be. ``hold_start``
    (s; None: the policy's own ``Policy.hold_start``, 0 for policies without one): the robot
    first holds its start pose (gripper open) while the world moves on and the policy's history
    fills, then queries (a policy that watches before it acts). ``command_filter``: the safety
    layer also keeps acceleration and jerk within the FR3's limits, as ``RealCore`` does on a
    real arm (``SafetyLayer.limit_acceleration``). ``on_tick(k, executor, trace)`` is called
    after every tick. Returns (outcome and metrics, trace).
    """
    check_execution(execution)
    if latency is not None and not (math.isfinite(latency) and latency >= 0):
        raise ValueError(f"latency must be a finite number of seconds >= 0, got {latency!r}")
    if guided_cost is not None and not (math.isfinite(guided_cost) and guided_cost > 0):
        raise ValueError(f"guided_cost must be a finite ratio > 0, got {guided_cost!r}")
    rtc = rtc or RTCConfig.for_execution(execution, horizon=policy.cfg.chunk)
    cost = {"plain": 1.0, "guided": 1.0}
    if JOINS[execution] == "guided" and latency:
        measured = guided_cost is None
        cost["guided"] = measure_guided_cost(policy, rtc) if measured else guided_cost
    expected = None if latency is None else {k: latency * c for k, c in cost.items()}
    ex = ChunkExecutor(execution, rtc, CONTROL_DT, expected=expected)
    trace = Trace(CONTROL_DT)
    safety = SafetyLayer(limit_acceleration=command_filter)
    obs = env.reset(seed)
    history = policy.new_history()
    q_cmd, info = np.asarray(obs.state[:7], np.float64), None
    pending, k = None, 0
    limit = max_seconds if max_seconds is not None else float("inf")
    if not (math.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"action_noise must be a finite std >= 0 (rad), got {action_noise!r}")
    noise = np.random.default_rng([0 if seed is None else int(seed), 5])
    hold = hold_ticks(policy, CONTROL_DT, hold_start)
    while not env.done and k * CONTROL_DT < limit:
        image = None if policy.camera is None else env.render(policy.camera)
        history.push(image, k * CONTROL_DT)
        if k < hold:  # watching: the start pose held, the world moves on
            _, cid, idx = ex.pop()  # an idle tick: nothing is planned yet
            _, info = env.step(np.concatenate([q_cmd, [1.0]]))
            record(trace, ex, k, k * CONTROL_DT, None, q_cmd, cid, idx, False)
            if on_tick is not None:
                on_tick(k, ex, trace)
            k += 1
            continue
        if pending is None and ex.wants_query():
            kind = ex.next_kind()
            t0 = time.perf_counter()
            motion = history.observation()
            trace.flow = getattr(motion, "flow_rgb", None)
            images, extra = sim_observation(
                policy, lambda c, im=image: im if c == policy.camera else env.render(c), env
            )
            chunk = policy.query(
                images,
                env.state(),
                motion,
                obs.instruction,
                generator=generator,
                **ex.query_kwargs(),
                **extra,
            )
            lat = time.perf_counter() - t0 if latency is None else latency * cost[kind]
            pending = (chunk, k, ex.ready_step(k, lat), lat, kind)
        if pending is not None and pending[2] <= k:
            chunk, s, _, lat, kind = pending
            deliver(ex, trace, chunk, s, k, lat, kind)
            pending = None
        a, cid, idx = ex.pop()
        if a is not None and action_noise:
            a = np.concatenate([a[:7] + noise.normal(0.0, action_noise, 7), a[7:]])
        safe = None if a is None else safety.filter(a, q_cmd)
        if safe is None:
            safety.hold()
            info = env.advance(CONTROL_DT) or info  # nothing moves under the frozen clock
        else:
            q_cmd = safe[0]
            _, info = env.step(np.concatenate([q_cmd, [safe[1]]]))
        record(trace, ex, k, k * CONTROL_DT, a, q_cmd, cid, idx, pending is not None)
        if on_tick is not None:
            on_tick(k, ex, trace)
        k += 1
    out = execution_metrics(trace)
    out.update(
        success=bool(info.success) if info else False,
        manipulation_score=float(env.manipulation_score()),
        failure_reason=info.failure_reason if info else None,
        clipped_position=safety.clipped_position,
        clipped_velocity=safety.clipped_velocity,
        limited=safety.limited,
        guided_cost=cost["guided"],
    )
    return out, trace
