"""Splicing, idle ticks and the inference delay of the rolling action queue."""

import numpy as np
import pytest

from dwamlib.rtc import ActionQueue, LatencyTracker


def chunk(start, h=16):
    return np.arange(start, start + h, dtype=float)[:, None] * np.ones((1, 2))


def test_splicing_drops_exactly_the_executed_actions():
    q = ActionQueue()
    assert q.pop() is None and q.idle_ticks == 1  # nothing planned yet: idle
    q.push(chunk(100), obs_step=1)  # arrives in the step it was asked for
    got = [q.pop()[0] for _ in range(13)]
    assert got == list(range(100, 113))
    assert len(q) == 3 and q.needs_query(3) and not q.needs_query(2)
    obs = q.step  # query from the observation of step 14
    q.pop(), q.pop()  # two actions executed while inference ran
    dropped = q.push(chunk(200), obs_step=obs)
    assert dropped == 2
    assert q.pop()[0] == 202  # the new chunk's action for the current step
    assert q.idle_ticks == 1 and q.dropped == 2


def test_idle_tick_when_the_plan_runs_out_and_chunk_from_the_future():
    q = ActionQueue()
    q.push(chunk(0, h=2), obs_step=0)
    assert q.pop() is not None and q.pop() is not None
    assert q.pop() is None and q.idle_ticks == 1
    with pytest.raises(ValueError, match="cannot arrive before"):
        q.push(chunk(0), obs_step=q.step + 1)
    with pytest.raises(ValueError, match="chunk must be"):
        q.push(np.zeros(16), obs_step=0)


def test_blend_merges_old_plan():
    q = ActionQueue()
    q.push(np.ones((16, 1)), obs_step=0)
    for _ in range(13):
        q.pop()
    q.push(np.zeros((16, 1)), obs_step=13, blend=(4, 0.5))
    assert [q.pop()[0] for _ in range(4)] == [0.5, 0.375, 0.25, 0.0]


def test_latency_to_delay_steps():
    lt = LatencyTracker(window=3)
    assert lt.delay_steps(0.05) == 1  # nothing measured yet
    for lat in (0.02, 0.053, 0.03):
        lt.record(lat)
    assert lt.estimate() == pytest.approx(0.053)
    assert lt.delay_steps(0.05) == 2
    assert lt.delay_steps(0.05, latency=0.1) == 3
    assert lt.delay_steps(0.05, latency=0.0) == 1
    for lat in (0.01, 0.01, 0.01):  # the window forgets old latencies
        lt.record(lat)
    assert lt.delay_steps(0.05) == 1
    with pytest.raises(ValueError, match="latency"):
        lt.record(float("nan"))
