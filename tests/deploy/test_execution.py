"""Execution modes on the simulator's clock, the safety layer and RTC through the policy."""

import numpy as np
import pytest
import torch

from dwamlib.deploy import SafetyLayer, simulate_execution
from dwamlib.motion import MotionHistory
from dwamlib.policy import Policy
from dwamlib.rtc import RTCConfig, make_prefix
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


def _derivatives(q, dt=0.05):
    """Velocity, acceleration and jerk of a command sequence (rest before the first)."""
    q = np.asarray(q)
    v = np.diff(q, axis=0, prepend=q[:1]) / dt
    a = np.diff(v, axis=0, prepend=np.zeros((1, 7))) / dt
    j = np.diff(a, axis=0, prepend=np.zeros((1, 7))) / dt
    return v, a, j


def test_the_command_filter_keeps_velocity_acceleration_and_jerk_within_the_fr3s():
    """Random jumpy targets (chunk switches, a 1 rad jump): every command's velocity,
    acceleration and jerk are within DQ_MAX, DDQ_MAX (libfranka's) and DDDQ_MAX, and a held
    target is reached with next to no overshoot; the velocity clip alone passes 50 rad/s^2."""
    from dwamlib.fr3 import DDDQ_MAX, DDQ_MAX

    rng = np.random.default_rng(0)
    targets = [HOME_Q + 0.05 * rng.standard_normal(7) for _ in range(60)]
    targets += [HOME_Q + 1.0] * 60  # a 1 rad jump, then held
    plain, smooth = SafetyLayer(dt=0.05), SafetyLayer(dt=0.05, limit_acceleration=True)
    qp, qs = [HOME_Q.copy()], [HOME_Q.copy()]
    for t in targets:
        qp.append(plain.filter(np.r_[t, 1.0], qp[-1])[0])
        qs.append(smooth.filter(np.r_[t, 1.0], qs[-1])[0])
    v, a, j = _derivatives(qs)
    assert np.all(np.abs(v) <= DQ_MAX + 1e-9) and np.all(np.abs(a) <= DDQ_MAX + 1e-6)
    assert np.all(np.abs(j) <= DDDQ_MAX + 1e-3)
    _, a_plain, _ = _derivatives(qp)
    assert np.abs(a_plain).max() > 50.0 and smooth.limited > 0
    # the held target is reached, passed by 5 mrad at most (the braking bound is per period)
    final = np.asarray(qs[-60:])
    np.testing.assert_allclose(final[-1], HOME_Q + 1.0, atol=1e-9)
    assert np.all(final <= HOME_Q + 1.0 + 5e-3)
    # after a hold the commands start again from rest
    smooth.hold()
    q0 = qs[-1]
    q1, _ = smooth.filter(np.r_[q0 + 0.5, 1.0], q0)
    assert np.all(np.abs(q1 - q0) <= DDQ_MAX * 0.05**2 + 1e-9)


def test_realcore_filters_acceleration_and_evaluation_can(policy):
    from dwamlib.deploy import RealCore
    from dwamlib.fr3 import DDQ_MAX
    from dwamlib.sim import MujocoRobot

    robot = MujocoRobot(make_env("line_cube", seed=0, cameras=("head",), clock="realtime"))
    assert RealCore(policy, robot, "pick up the cube").safety.limit_acceleration
    out, trace = _run(policy, "realcore", 0.1, command_filter=True)
    _, a, _ = _derivatives(trace.q)
    moving = np.asarray(trace.executed)
    assert moving.sum() > 10 and np.all(np.abs(a[moving]) <= DDQ_MAX + 1e-6)
    assert out["limited"] >= 0


PAPER = 0.1737  # s, the paper's query latency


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


def test_latency_beyond_the_horizon_idles_unless_the_request_adapts(policy):
    late = dict(execution_horizon=12)  # request with 4 actions left
    fixed = RTCConfig(adaptive=False, **late)
    out, _ = _run(policy, "realcore", 0.26, rtc=fixed)  # 6 ticks of delay, 4 actions left
    assert out["idle_ticks"] > 6
    out, tr = _run(policy, "realcore", 0.26, rtc=RTCConfig(**late))  # asks with 7 left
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
    rtc = RTCConfig()
    guided = policy(
        *args, generator=torch.Generator().manual_seed(2), prefix=make_prefix(prev[:10], 4, rtc)
    )
    hard = policy(
        *args,
        generator=torch.Generator().manual_seed(2),
        prefix=make_prefix(prev[:10], 4, rtc, join="hard"),
    )
    err = lambda a, i: np.abs(a[i] - prev[i]).mean()  # noqa: E731
    assert err(guided, slice(0, 4)) < 0.25 * err(free, slice(0, 4))
    assert err(guided, 4) < 0.5 * err(free, 4)  # the first executed action is pulled too
    np.testing.assert_allclose(hard[:4], prev[:4], atol=1e-4)
    sg = policy(  # the stop-gradient guidance pulls the prefix too, without a backward pass
        *args,
        generator=torch.Generator().manual_seed(2),
        prefix=make_prefix(prev[:10], 4, RTCConfig.for_execution("rtc_sg")),
    )
    assert err(sg, slice(0, 4)) < 0.25 * err(free, slice(0, 4))
    assert not np.array_equal(sg, guided)
    im = policy.imagine(
        obs.images,
        obs.state,
        hist.observation(),
        obs.instruction,
        generator=torch.Generator().manual_seed(2),
    )
    np.testing.assert_allclose(im.actions, free, atol=1e-5)  # the same sample, plus its future
    assert im.frames.shape[1:] == (64, 64, 3) and 0 <= im.frames.min() <= im.frames.max() <= 1
    with pytest.raises(ValueError, match="horizon"):
        policy(*args, prefix=make_prefix(prev[:10], 4, RTCConfig(horizon=20)))
    env.close()


class _Recording:
    """Wraps a policy: records each query's prefix, answers the ``nan_on``-th query with NaN."""

    def __init__(self, policy, nan_on=None):
        self.policy, self.nan_on, self.calls, self.prefixes = policy, nan_on, 0, []
        self.camera, self.cameras, self.cfg = policy.camera, policy.cameras, policy.cfg

    def new_history(self):
        return self.policy.new_history()

    def query(self, *a, **kw):
        self.calls += 1
        self.prefixes.append(kw.get("prefix"))
        chunk = self.policy.query(*a, **kw)
        return np.full_like(chunk, np.nan) if self.calls == self.nan_on else chunk


def test_a_nan_chunk_is_refused_and_never_guides_the_next(policy):
    rec = _Recording(policy, nan_on=2)
    out, tr = _run(rec, "rtc", PAPER, seconds=3.0, guided_cost=1.9)
    assert out["refused_chunks"] == tr.refused_chunks == 1
    assert len(tr.chunks) >= rec.calls - 2  # every other chunk entered (the last may be in flight)
    assert all(np.isfinite(c["chunk"]).all() for c in tr.chunks)
    later = [p for p in rec.prefixes[2:] if p is not None]
    assert later and all(np.isfinite(p.actions).all() for p in later)
    # the robot moves again after the refused chunk: actions from chunks 1, 2, ... run
    assert len({c for c in tr.chunk if c >= 1}) >= 2
    assert np.isfinite(np.asarray(tr.q)).all()


def test_guided_queries_pay_their_cost_and_know_their_delay(policy):
    rec = _Recording(policy)
    out, tr = _run(rec, "rtc", PAPER, seconds=3.0, guided_cost=1.9)
    kinds = [c["kind"] for c in tr.chunks]
    assert kinds[0] == "plain" and set(kinds[1:]) == {"guided"}
    d_plain = int(np.floor(PAPER / 0.05)) + 1  # 4
    d_guided = int(np.floor(1.9 * PAPER / 0.05)) + 1  # 7
    assert [c["arrival"] - c["obs_step"] for c in tr.chunks] == [d_plain] + [d_guided] * (
        len(kinds) - 1
    )
    assert tr.chunks[1]["latency"] == pytest.approx(1.9 * PAPER)
    # every guided query froze exactly the actions that really ran while it was computed,
    # the very first one included (no guided latency had been observed yet)
    delays = [p.delay for p in rec.prefixes if p is not None]
    assert delays == [d_guided] * len(delays)
    assert all(p.soft >= 1 for p in rec.prefixes if p is not None)
    assert out["idle_ticks"] == d_plain and out["guided_cost"] == 1.9


def test_guided_switch_lands_nearer_the_old_plan_than_a_naive_one(policy):
    naive, _ = _run(policy, "realcore", PAPER, seconds=3.0)
    guided, _ = _run(policy, "rtc", PAPER, seconds=3.0, guided_cost=1.0)
    assert guided["switch_gap"] < 0.5 * naive["switch_gap"]


def test_rtc_fallback_runs_synchronously_beyond_the_soft_region(policy):
    """``rtc_fallback``: guided while the guided delay fits (d < H - s = 10), synchronous
    execution beyond (naive switching, whose unguided delay may still fit, is no better rung)."""
    # 174 ms, guided 1.9x: d = 7 fits, so the fallback is exactly RTC
    rtc, tr_rtc = _run(policy, "rtc", PAPER, seconds=3.0, guided_cost=1.9)
    fb, tr_fb = _run(policy, "rtc_fallback", PAPER, seconds=3.0, guided_cost=1.9)
    np.testing.assert_array_equal(np.asarray(tr_fb.q), np.asarray(tr_rtc.q))
    assert fb["fallback_queries"] == 0 and {c["mode"] for c in tr_fb.chunks} == {"guided"}
    # 400 ms, guided 1.67x: the guided d = 14 does not fit (the unguided d = 9 would):
    # synchronous from the first query on, exactly as ``sync``
    rec = _Recording(policy)
    fb, tr_fb = _run(rec, "rtc_fallback", 0.4, seconds=3.0, guided_cost=1.67)
    sync, tr_sync = _run(policy, "sync", 0.4, seconds=3.0)
    assert all(p is None for p in rec.prefixes)  # no query was guided
    assert [c["mode"] for c in tr_fb.chunks] == ["sync"] * len(tr_fb.chunks)
    assert fb["fallback_queries"] == len(tr_fb.chunks) >= 2
    assert [c["arrival"] - c["obs_step"] for c in tr_fb.chunks] == [8] * len(tr_fb.chunks)
    assert tr_fb.executed == tr_sync.executed
    np.testing.assert_array_equal(np.asarray(tr_fb.q), np.asarray(tr_sync.q))
    # 600 ms: the same
    fb, tr_fb = _run(policy, "rtc_fallback", 0.6, seconds=3.0, guided_cost=1.67)
    sync, tr_sync = _run(policy, "sync", 0.6, seconds=3.0)
    assert {c["mode"] for c in tr_fb.chunks} == {"sync"}
    assert fb["idle_ticks"] == sync["idle_ticks"]
    np.testing.assert_array_equal(np.asarray(tr_fb.q), np.asarray(tr_sync.q))
    # the same 600 ms without the fallback: RTC idles less but runs actions 13 steps stale
    rtc, _ = _run(policy, "rtc", 0.6, seconds=3.0, guided_cost=1.67)
    assert rtc["fallback_queries"] == 0 and rtc["timing_offset_ms"] == 0.0


def test_a_held_start_watches_the_target_move_before_the_first_query(policy):
    """``hold_start``: the arm holds its start pose (gripper open) while the frozen clock's world
    still moves, and the first query sees a history of that many frames."""
    seen = []

    class Watch:  # the policy's own history, recording what each query observes
        def __init__(self, h):
            self.h = h

        def push(self, image, t):
            self.h.push(image, t)

        def observation(self):
            obs = self.h.observation()
            seen.append(obs)
            return obs

    class Watching:
        def __init__(self, p):
            self.p = p

        def new_history(self):
            return Watch(self.p.new_history())

        def __getattr__(self, name):
            return getattr(self.p, name)

    env = make_env("line_cube", seed=0, clock="frozen", cameras=("head",))
    env.reset(0)
    start, moved = env.target_position().copy(), []
    out, trace = simulate_execution(  # the policy's own rule (Policy.hold_start)
        Watching(Policy.untrained(seed=0).with_hold_start(0.4)),
        env,
        execution="sync",
        latency=0.0,
        seed=0,
        max_seconds=1.0,
        generator=torch.Generator().manual_seed(0),
        on_tick=lambda k, ex, tr: moved.append(env.target_position().copy()),
    )
    env.close()
    assert np.linalg.norm(moved[7] - start) > 0.01  # the target moved on while the arm held
    assert [c["obs_step"] for c in trace.chunks] == [8]  # the first query after 8 ticks
    assert trace.executed[:8] == [False] * 8 and all(trace.executed[8:])
    np.testing.assert_allclose(np.asarray(trace.q[:8]), np.asarray(trace.q[:1]).repeat(8, 0))
    assert out["idle_ticks"] == 8
    # the first query has a history: the two newest intervals (oldest first) end at 4 and 8
    assert list(seen[0].interval_valid) == [False, False, True, True]
    with pytest.raises(ValueError, match="hold_start"):
        _run(policy, "sync", 0.0, hold_start=-1.0)
