"""Execution modes on the simulator's clock, the safety layer and RTC through the policy."""

import numpy as np
import pytest
import torch

from dwamlib.deploy import SafetyLayer, simulate_execution
from dwamlib.motion import MotionHistory
from dwamlib.rtc import RTCConfig
from dwamlib.sim import make_env
from dwamlib.sim.robot import DQ_MAX, HOME_Q, Q_MAX, Q_MIN


def test_safety_layer_enforces_limits_and_refuses_nan():
    s = SafetyLayer(dt=0.05)
    last = HOME_Q.copy()
    far = np.concatenate([Q_MAX + 1.0, [2.0]])
    q, g = s.filter(far, last)
    assert g == 1.0
    np.testing.assert_allclose(np.abs(q - last), np.minimum(DQ_MAX * 0.05, np.abs(Q_MAX - last)))
    assert s.clipped_position == 7 and s.clipped_velocity >= 1
    # many steps towards the far target end exactly on the position limit
    for _ in range(200):
        q, _ = s.filter(far, q)
    np.testing.assert_allclose(q, Q_MAX)
    q, _ = s.filter(np.concatenate([Q_MIN - 5, [0.0]]), Q_MIN.copy())
    np.testing.assert_allclose(q, Q_MIN)
    assert s.filter(np.full(8, np.nan), last) is None and s.refused == 1
    with pytest.raises(ValueError, match=r"\(8,\)"):
        s.filter(np.zeros(7), last)


def _run(policy, execution, latency, seconds=2.0, **kw):
    env = make_env("line_cube", seed=0, clock="realtime", cameras=("head",))
    out, trace = simulate_execution(
        policy,
        env,
        execution=execution,
        latency=latency,
        seed=0,
        max_seconds=seconds,
        generator=torch.Generator().manual_seed(0),
        **kw,
    )
    env.close()
    return out, trace


def test_sync_idles_for_the_latency_and_async_does_not(policy):
    lat = 0.12  # 2.4 control periods
    sync, tr_s = _run(policy, "sync", lat)
    real, tr_r = _run(policy, "realcore", lat)
    # synchronous: every chunk waits ceil(0.12 / 0.05) = 3 ticks and runs 16 actions late by it
    # ticks 0-2 idle, 3-18 chunk 0, 19-21 idle, 22-37 chunk 1, 38-39 idle (a third query)
    assert sync["ticks"] == 40 and sync["queries"] == 2
    assert sync["idle_ticks"] == 8
    assert [c["arrival"] - c["obs_step"] for c in tr_s.chunks] == [3, 3]
    assert sync["timing_offset_ms"] == pytest.approx(150.0)
    assert sync["gap_ms"] == pytest.approx(150.0)
    # RealCore: only the very first chunk is waited for (queue empty at the start); afterwards
    # the prefetch at 4 remaining covers floor(0.12 / 0.05) + 1 = 3 ticks of delay
    assert real["idle_ticks"] == 3
    assert real["timing_offset_ms"] == 0.0
    first = tr_r.chunks[1]
    assert first["arrival"] - first["obs_step"] == 3


def test_latency_beyond_the_fixed_budget_idles_unless_prefetch_adapts(policy):
    fixed = RTCConfig(adaptive_prefetch=False)
    out, _ = _run(policy, "realcore", 0.26, rtc=fixed)  # 6 ticks of delay, 3 actions left
    assert out["idle_ticks"] > 6
    out, tr = _run(policy, "realcore", 0.26)  # asks for the next chunk with 6 actions left
    first = tr.executed.index(True)
    assert first == 6 and all(tr.executed[first:])


def test_rtc_freezes_the_prefix_through_the_policy(policy):
    hist = MotionHistory()
    env = make_env("line_cube", seed=0, cameras=("head",))
    obs = env.reset(0)
    for t in range(6):
        hist.push(env.render("head"), 0.05 * t)
    prev = policy(
        obs.images, obs.state, hist, obs.instruction, generator=torch.Generator().manual_seed(1)
    )
    args = (obs.images, obs.state, hist, obs.instruction)
    free = policy(*args, generator=torch.Generator().manual_seed(2))
    rtc = RTCConfig(execution_horizon=13, inference_delay=2)
    guided = policy(
        *args,
        generator=torch.Generator().manual_seed(2),
        prev_actions=prev[:3],
        inference_delay=2,
        rtc=rtc,
    )
    hard = policy(
        *args,
        generator=torch.Generator().manual_seed(2),
        prev_actions=prev[:3],
        inference_delay=2,
        rtc=RTCConfig(method="hard"),
    )
    err = lambda a: np.abs(a[:2] - prev[:2]).mean()  # noqa: E731
    assert err(guided) < 0.25 * err(free)
    np.testing.assert_allclose(hard[:2], prev[:2], atol=1e-4)
    with pytest.raises(ValueError, match="return_future"):
        policy(*args, prev_actions=prev[:3], rtc=rtc, return_future=True)
    env.close()
