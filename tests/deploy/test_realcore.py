"""The wall-clock runtime: the policy in its own process, watchdog, hung and failing policies."""

import itertools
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


def _queued_when_asked(tr, chunk) -> int:
    """The actions still queued at the tick ``chunk`` was asked for (0 if that tick was missed)."""
    at = {s: i for i, s in enumerate(tr.steps)}
    return tr.queue_len[at[chunk["obs_step"]]] if chunk["obs_step"] in at else 0


def _unexplained_idle_ticks(tr) -> list[int]:
    """The idle ticks after the first executed one that neither a late chunk nor a stall of the
    loop explains. Each idle tick waits for the next chunk; that chunk was late if its round trip
    (ticks) exceeded the actions still queued when it was asked for; the loop stalled if it
    missed periods (a gap in ``tr.steps``: their actions were dropped) since then."""
    first = tr.executed.index(True)
    steps = tr.steps
    stalls = [steps[j] for j in range(1, len(steps)) if steps[j] - steps[j - 1] > 1]
    out = []
    for i in range(first + 1, len(steps)):
        if tr.executed[i]:
            continue
        s = steps[i]
        nxt = [c for c in tr.chunks if c["arrival"] >= s]
        if not nxt:  # the run ended while it waited
            continue
        c = min(nxt, key=lambda c: c["arrival"])
        late = c["arrival"] - c["obs_step"] > _queued_when_asked(tr, c)
        stalled = any(c["obs_step"] < g <= s for g in stalls)
        if not (late or stalled):
            out.append(s)
    return out


def test_realtime_episode_asks_for_each_chunk_while_the_last_one_runs(policy):
    robot = _robot()
    core = RealCore(policy, robot, robot.instruction, execution="rtc", seed=0)
    out = core.run(2.5)
    tr = core.trace
    first = tr.executed.index(True)
    assert out["queries"] >= 3
    # every chunk after the first is asked for while the last one still has actions queued, so
    # the queue runs dry only when a chunk takes longer than the actions left when it was asked
    # for: on a quiet machine never (the request leaves H - s = 10 actions for a ~100 ms query).
    # On the wall clock of a shared 2-core machine a query can still overrun, or the loop can
    # miss periods (their actions are dropped); each idle tick must be explained by one of the
    # two. An execution that waits for its chunks asks with an empty queue and idles on every
    # query however fast it is (execution="sync" asks with 0 actions queued, idling 4-5 ticks)
    # a request finds the queue empty only after the chunk before it was late or the loop
    # stalled (a loaded machine can do both); otherwise it always leaves actions queued
    stalls = [b for a, b in zip(tr.steps, tr.steps[1:], strict=False) if b - a > 1]
    for before, c in zip(tr.chunks, tr.chunks[1:], strict=False):
        if _queued_when_asked(tr, c) == 0:
            late = before["arrival"] - before["obs_step"] > _queued_when_asked(tr, before)
            stalled = any(before["obs_step"] < g <= c["obs_step"] for g in stalls)
            assert late or stalled, (c, [_queued_when_asked(tr, x) for x in tr.chunks])
    assert max(_queued_when_asked(tr, c) for c in tr.chunks[1:]) >= 1
    unexplained = _unexplained_idle_ticks(tr)
    assert unexplained == [], (unexplained, out)
    assert tr.steps[first] == tr.chunks[0]["arrival"]  # only the first chunk is waited for
    assert {c["kind"] for c in tr.chunks[1:]} == {"guided"}
    assert set(out["warmup_latency_ms"]) == {"plain", "guided"}
    # the simulator advanced one control period per tick, in step with the wall clock, and one
    # per hold of the warm-up and of stopping the inference process (held every period)
    periods = robot.env.time / 0.05
    assert periods == pytest.approx(round(periods), abs=1e-6)
    assert round(periods) >= out["ticks"] + out["late_ticks"] + 1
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
        _Slow(policy, slow_call=4), robot, robot.instruction, execution="realcore", timeout=0.8
    )
    out = core.run(3.6)
    tr = core.trace
    idle = [i for i, e in enumerate(tr.executed) if not e]
    first = tr.executed.index(True)
    dry = [i for i in idle if i > first]
    # the stall: the longest run of consecutive idle ticks (a stall of the shared machine can
    # leave a stray idle tick elsewhere)
    runs = [[i for _, i in g] for _, g in itertools.groupby(enumerate(dry), lambda p: p[1] - p[0])]
    stall = max(runs, key=len)
    lo, hi = stall[0], stall[-1]
    assert len(stall) >= 5  # the queue ran dry while the query stalled
    held = np.asarray(tr.q[lo - 1 : hi + 1])
    assert np.all(held == held[0])  # and the command stayed where it was
    assert out["timeouts"] >= 1
    # the stalled chunk came back 2 s old: discarded as stale (timeout 0.8 s), asked again,
    # and the robot moves on
    assert out["stale_chunks"] == 1
    assert any(tr.executed[hi + 1 :])
    robot.close()


def test_a_hung_policy_is_held_every_period_aborted_and_cleaned_up(policy):
    robot = _CountingRobot(make_env("line_cube", seed=0, clock="realtime", cameras=("head",)))
    hung = _Slow(policy, slow_call=4, seconds=3600.0)
    core = RealCore(
        hung, robot, robot.instruction, execution="realcore", timeout=0.6, abort_after=1.5
    )
    with pytest.raises(InferenceError, match="stalled"):
        core.run(30.0)
    t_raise = time.perf_counter()
    tr = core.trace
    in_flight = [i for i, f in enumerate(tr.in_flight) if f]
    # from the tick the hung query was asked for (the first in flight once the last chunk had
    # come), the loop ticked on the wall clock until abort_after had passed, and gave up within
    # one more period
    start = min(i for i in in_flight if tr.steps[i] >= tr.chunks[-1]["arrival"])
    assert (tr.steps[-1] + 1 - tr.steps[start]) * core.dt <= 1.5 + 2 * core.dt
    # held every period while the process was stopped, up to the moment run() returned
    assert t_raise - robot.log[-1][1] < 0.5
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


def test_a_policy_that_hangs_in_the_warm_up_is_held_and_aborted_within_abort_after(policy):
    robot = _CountingRobot(make_env("line_cube", seed=0, clock="realtime", cameras=("head",)))
    hung = _Slow(policy, slow_call=1, seconds=3600.0)  # the very first (warm-up) query hangs
    core = RealCore(
        hung, robot, robot.instruction, execution="realcore", timeout=0.5, abort_after=1.0
    )
    t0 = time.perf_counter()
    with pytest.raises(InferenceError, match="warm-up"):
        core.run(30.0)
    took = time.perf_counter() - t0
    holds = [t for k, t in robot.log if k == "hold"]
    assert not any(k == "command" for k, _ in robot.log)  # nothing moved
    assert len(holds) >= 10  # held every period while the query hung (1 s at 20 Hz)
    assert np.diff(holds).max() < 5 * core.dt  # never left unattended (a loaded machine)
    assert took < 1.0 + 10.0  # abort_after, plus starting and stopping the process
    assert not core.inference.alive
    robot.close()


def test_a_dead_inference_process_is_one_error_type_on_submit_and_poll(policy):
    import signal

    from dwamlib.deploy.inference import InferenceProcess

    proc = InferenceProcess(policy, threads=1).start()
    try:
        os.kill(proc.pid, signal.SIGKILL)
        deadline = time.perf_counter() + 10
        while proc.alive and time.perf_counter() < deadline:
            time.sleep(0.05)
        obs = core_observation(policy)
        with pytest.raises(InferenceError):
            for _ in range(50):  # the pipe may take a few writes to report the dead reader
                proc.submit(*obs, "pick", {})
        with pytest.raises(InferenceError):
            proc.poll()
    finally:
        proc.close()


def core_observation(policy):
    """(images, state, motion) of a first observation, as RealCore submits them."""
    from dwamlib.fr3 import HOME_Q

    frame = np.zeros((64, 64, 3), np.uint8)
    hist = policy.new_history()
    hist.push(frame, 0.0)
    return {c: frame for c in policy.cameras}, np.concatenate([HOME_Q, [1.0]]), hist.observation()


def test_submit_never_blocks_on_a_hung_child_and_close_still_stops_it(policy):
    from dwamlib.deploy.inference import InferenceProcess

    proc = InferenceProcess(_Slow(policy, slow_call=1, seconds=3600.0), threads=1).start()
    try:
        images, state, motion = core_observation(policy)
        big = {c: np.zeros((128, 160, 3), np.uint8) for c in images}  # ~60 KB a message
        t0 = time.perf_counter()
        proc.submit(images, state, motion, "pick", {})  # the child takes it and hangs
        for _ in range(20):  # far more than the pipe holds while nobody reads
            proc.submit(big, state, motion, "pick", {})
        assert time.perf_counter() - t0 < 1.0  # returned at once, every time
        assert proc.poll() == []  # nothing answered, nothing raised: it is merely hung
    finally:
        t1 = time.perf_counter()
        proc.close()
    assert time.perf_counter() - t1 < 10.0 and not proc.alive
