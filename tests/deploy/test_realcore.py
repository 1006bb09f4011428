"""The wall-clock runtime: the policy in its own process, watchdog, hung and failing policies."""

import os
import time

import numpy as np
import pytest

from dwamlib.deploy import InferenceError, RealCore
from dwamlib.sim import MujocoRobot, make_env


def _robot(seed=0):
    return MujocoRobot(make_env("line_cube", seed=seed, clock="realtime", cameras=("head",)))


def _gone(pid) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_realtime_episode_has_no_idle_tick_after_the_first_chunk(policy):
    robot = _robot()
    core = RealCore(policy, robot, robot.instruction, execution="rtc", seed=0)
    out = core.run(2.5)
    tr = core.trace
    first = tr.executed.index(True)
    # the budget: the chunk is requested with H - s = 10 actions left (more if the delay needs)
    budget_ms = 1e3 * core.dt * (core.ex.request_at() - 1)
    assert out["latency_p95_ms"] < budget_ms, out
    assert out["queries"] >= 3
    # after the first chunk the queue never runs dry: each chunk is asked for while the last
    # one still runs. The test runs on the wall clock of a shared 2-core machine, where a stall
    # of the whole machine can cost a tick or two; an execution that waits for its chunks
    # idles every query (execution="sync" idles 9 ticks after the first chunk here)
    dry = sum(e is False for e in tr.executed[first:])
    assert dry <= 2, (dry, out)
    assert first <= 4  # only the first chunk is waited for
    assert {c["kind"] for c in tr.chunks[1:]} == {"guided"}
    assert set(out["warmup_latency_ms"]) == {"plain", "guided"}
    # the simulator advanced one control period per tick, in step with the wall clock
    assert robot.env.time == pytest.approx(0.05 * (out["ticks"] + out["late_ticks"] + 1), abs=1e-6)
    assert not core.inference.alive and _gone(core.inference.pid)
    robot.close()


class _Slow:
    """A policy (picklable: it runs in the inference process) whose ``slow_call``-th query takes
    ``seconds`` longer; ``fail`` raises instead."""

    def __init__(self, policy, slow_call=3, seconds=2.0, fail=False):
        self.policy, self.slow_call, self.seconds, self.fail = policy, slow_call, seconds, fail
        self.camera, self.cameras, self.cfg = policy.camera, policy.cameras, policy.cfg
        self.calls = 0

    def new_history(self):
        return self.policy.new_history()

    def query(self, *a, **kw):
        self.calls += 1
        if self.fail:
            raise RuntimeError("boom")
        if self.calls == self.slow_call:
            time.sleep(self.seconds)
        return self.policy.query(*a, **kw)


class _CountingRobot(MujocoRobot):
    def __init__(self, env):
        super().__init__(env)
        self.log = []  # per control period: "command" or "hold", with the wall time

    def command(self, q, gripper):
        self.log.append(("command", time.perf_counter()))
        super().command(q, gripper)

    def hold(self):
        self.log.append(("hold", time.perf_counter()))
        super().hold()


def test_watchdog_holds_position_when_inference_stalls(policy):
    robot = _robot()
    # warm-up: 2 queries, then the first real one; the second real one stalls 2 s
    core = RealCore(
        _Slow(policy, slow_call=4), robot, robot.instruction, execution="realcore", timeout=0.3
    )
    out = core.run(3.6)
    tr = core.trace
    idle = [i for i, e in enumerate(tr.executed) if not e]
    first = tr.executed.index(True)
    dry = [i for i in idle if i > first]
    assert len(dry) >= 5  # the queue ran dry while the query stalled
    last = dry[0] - 1
    held = np.asarray(tr.q[last : dry[-1] + 1])
    assert np.all(held == held[0])  # and the command stayed where it was
    assert out["timeouts"] >= 1
    # the stalled chunk came back 2 s old: discarded as stale (timeout 0.3 s), asked again,
    # and the robot moves on
    assert out["stale_chunks"] == 1
    assert any(tr.executed[dry[-1] + 1 :])
    robot.close()


def test_a_hung_policy_is_held_every_period_aborted_and_cleaned_up(policy):
    robot = _CountingRobot(make_env("line_cube", seed=0, clock="realtime", cameras=("head",)))
    hung = _Slow(policy, slow_call=4, seconds=3600.0)
    core = RealCore(
        hung, robot, robot.instruction, execution="realcore", timeout=0.3, abort_after=1.0
    )
    with pytest.raises(InferenceError, match="stalled"):
        core.run(30.0)
    t_raise = time.perf_counter()
    tr = core.trace
    in_flight = [i for i, f in enumerate(tr.in_flight) if f]
    # from the tick the hung query was asked for, the loop ticked on the wall clock until
    # abort_after had passed, and gave up within one more period
    start = max(i for i in in_flight if i == 0 or not tr.in_flight[i - 1])
    assert (len(tr.steps) - start) * core.dt <= 1.0 + 2 * core.dt
    assert t_raise - robot.log[-1][1] < 2.5  # the process was stopped promptly
    # every control period got a command or a hold, also after the queue ran dry
    kinds = [k for k, _ in robot.log]
    assert kinds.count("command") + kinds.count("hold") >= len(tr.steps)
    dry = [i for i, e in enumerate(tr.executed) if not e and i > tr.executed.index(True)]
    assert len(dry) >= 5 and in_flight
    gaps = np.diff([t for _, t in robot.log[-len(dry) :]])
    assert gaps.max() < 3 * core.dt  # held every period, never left unattended
    assert not core.inference.alive and _gone(core.inference.pid)
    robot.close()


def test_inference_error_stops_the_run_cleanly(policy):
    robot = _robot()
    core = RealCore(_Slow(policy, fail=True), robot, robot.instruction, warmup=False)
    with pytest.raises(InferenceError, match="boom"):
        core.run(2.0)
    assert not core.inference.alive
    robot.close()


def test_an_unpicklable_policy_is_named(policy):
    class Local(_Slow):  # defined in a function: cannot be sent to another process
        pass

    robot = _robot()
    core = RealCore(Local(policy), robot, robot.instruction)
    with pytest.raises(InferenceError, match="its own process"):
        core.run(1.0)
    robot.close()


def test_ctrl_c_ends_with_a_summary(policy):
    robot = _robot()

    def interrupt(k, ex, trace):
        if k == 5:
            raise KeyboardInterrupt

    core = RealCore(policy, robot, robot.instruction, on_tick=interrupt)
    out = core.run(5.0)
    assert out["interrupted"] and out["ticks"] + out["late_ticks"] == 6
    assert not core.inference.alive
    robot.close()
