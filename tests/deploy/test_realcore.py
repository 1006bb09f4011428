"""The wall-clock runtime: no idle ticks within the latency budget, watchdog, clean shutdown."""

import threading

import numpy as np
import pytest
import torch

from dwamlib.deploy import InferenceError, MujocoRobot, RealCore
from dwamlib.sim import make_env


def _robot(seed=0):
    return MujocoRobot(make_env("line_cube", seed=seed, clock="realtime", cameras=("head",)))


def _threads():
    return [t for t in threading.enumerate() if t.name == "dwamlib-control"]


def test_realtime_episode_has_no_idle_tick_after_the_first_chunk(policy):
    robot = _robot()
    core = RealCore(
        policy,
        robot,
        robot.instruction,
        execution="rtc",
        generator=torch.Generator().manual_seed(0),
    )
    out = core.run(2.5)
    tr = core.trace
    first = tr.executed.index(True)
    # the budget: the chunk is requested with prefetch - 1 actions left (4 - 1 = 3 ticks, more
    # when the measured delay asks for it)
    budget_ms = 1e3 * core.dt * (core.ex.prefetch() - 1)
    assert out["latency_p95_ms"] < budget_ms, out
    assert out["queries"] >= 3
    assert not any(e is False for e in tr.executed[first:]), out
    assert first <= 4  # only the first chunk is waited for
    # the simulator advanced one control period per tick, in step with the wall clock
    assert robot.env.time == pytest.approx(0.05 * (out["ticks"] + out["late_ticks"] + 1), abs=1e-6)
    assert not _threads()
    robot.close()


class _Stalling:
    """A policy whose queries after the warm-up and the first one block until released."""

    def __init__(self, policy):
        self.policy, self.calls, self.release = policy, 0, threading.Event()
        self.camera = policy.camera

    def new_history(self):
        return self.policy.new_history()

    def query(self, *a, **kw):
        self.calls += 1
        if self.calls > 2:
            self.release.wait(10)
        return self.policy.query(*a, **kw)


def test_watchdog_holds_position_when_inference_stalls(policy):
    robot = _robot()
    stall = _Stalling(policy)
    core = RealCore(
        stall, robot, robot.instruction, execution="realcore", timeout=0.3, abort_after=5.0
    )
    core.on_tick = lambda k, c: k == 0 and threading.Timer(2.0, stall.release.set).start()
    out = core.run(1.6)
    tr = core.trace
    last = max(i for i, e in enumerate(tr.executed) if e)
    assert last < len(tr.executed) - 5  # the queue ran dry
    held = np.asarray(tr.q[last:])
    assert np.all(held == held[0])  # and the command stayed where it was
    assert not any(tr.executed[last + 1 :])
    assert out["timeouts"] >= 1  # the stalled query (under load the first may count too)
    robot.close()


class _Failing(_Stalling):
    def query(self, *a, **kw):
        raise RuntimeError("boom")


def test_inference_error_stops_the_run_cleanly(policy):
    robot = _robot()
    core = RealCore(_Failing(policy), robot, robot.instruction, warmup=False)
    with pytest.raises(InferenceError, match="boom"):
        core.run(2.0)
    assert not _threads()
    robot.close()


def test_ctrl_c_ends_with_a_summary(policy):
    robot = _robot()

    def interrupt(k, core):
        if k == 5:
            raise KeyboardInterrupt

    core = RealCore(policy, robot, robot.instruction, on_tick=interrupt)
    out = core.run(5.0)
    assert out["interrupted"] and out["ticks"] + out["late_ticks"] == 6
    assert not _threads()
    robot.close()
