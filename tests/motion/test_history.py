"""History intervals at the episode start, streaming against offline, and the episode precompute."""

import numpy as np
import pytest

from dwamlib.motion import (
    EpisodeMotion,
    MotionConfig,
    MotionHistory,
    history_intervals,
    motion_observation,
    precompute_episode,
)
from dwamlib.motion.synthetic import constant_velocity

CFG = MotionConfig()


@pytest.fixture(scope="module")
def episode():
    # 0.5 px per frame; uneven physical timestamps (jittered 20 Hz clock)
    rng = np.random.default_rng(0)
    seq = constant_velocity(
        44,
        (0.5, 0.25),
        start=(6.0, 10.0),
        object_size=30,
        seed=2,
        timestamps=np.cumsum(rng.uniform(0.04, 0.06, 44)),
    )
    return seq


def test_endpoints_follow_the_paper():
    iv = history_intervals(20, CFG)
    np.testing.assert_array_equal(iv, [[0, 4], [4, 8], [8, 12], [12, 16], [16, 20]])
    assert history_intervals(20, MotionConfig(history_count=2, policy_stride=3)).tolist() == [
        [11, 14],
        [14, 17],
        [17, 20],
    ]


def test_episode_start_intervals_are_invalid(episode):
    f, ts = episode.frames, episode.timestamps
    o = motion_observation(f, ts, 4, CFG)
    np.testing.assert_array_equal(o.interval_valid, [False, False, False, True])
    assert not o.flow_rgb[:3].any() and not o.features[:3].any()
    assert not o.acceleration_valid.any()
    o = motion_observation(f, ts, 16, CFG)
    np.testing.assert_array_equal(o.interval_valid, [True] * 4)
    np.testing.assert_array_equal(o.acceleration_valid, [False, True, True, True])
    o = motion_observation(f, ts, 20, CFG)
    assert o.acceleration_valid.all()
    np.testing.assert_array_equal(o.intervals[:, 1], [8, 12, 16, 20])
    # displacement 4 frames x (0.5, 0.25) px; durations are the physical ones
    np.testing.assert_allclose(
        o.features[:, 4], ts[[8, 12, 16, 20]] - ts[[4, 8, 12, 16]], rtol=1e-5
    )


def _same(a, b):
    np.testing.assert_array_equal(a.flow_rgb, b.flow_rgb)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.interval_valid, b.interval_valid)
    np.testing.assert_array_equal(a.acceleration_valid, b.acceleration_valid)
    np.testing.assert_array_equal(a.pixel_valid, b.pixel_valid)
    np.testing.assert_array_equal(a.intervals, b.intervals)


def test_streaming_and_precompute_equal_offline(episode):
    f, ts = episode.frames, episode.timestamps
    ep = precompute_episode(f, ts, CFG)
    hist = MotionHistory(CFG)
    for t in range(len(f)):
        hist.push(f[t], ts[t])
        if t % 3 == 0 or t > 36:
            offline = motion_observation(f, ts, t, CFG)
            _same(hist.observation(), offline)
            _same(ep.observation(t), offline)


def test_streaming_reuses_intervals(episode):
    f, ts = episode.frames, episode.timestamps
    hist = MotionHistory(CFG)
    counts = []
    for t in range(len(f)):
        hist.push(f[t], ts[t])
        if t % 4 == 0:
            before = hist.intervals_computed
            hist.observation()
            counts.append(hist.intervals_computed - before)
    assert all(c == 1 for c in counts[5:]), counts  # one new interval per query every Delta steps
    hist.reset()
    before = hist.intervals_computed
    for t in range(0, len(f), 1):
        hist.push(f[t], ts[t])
        if t % 16 == 15:
            before = hist.intervals_computed
            hist.observation()
            last = hist.intervals_computed - before
    assert last == 4  # every 16 steps: K new intervals, one reused


def test_streaming_rejects_bad_input():
    h = MotionHistory(CFG)
    with pytest.raises(RuntimeError, match="before any push"):
        h.observation()
    frame = np.zeros((32, 32, 3), np.uint8)
    h.push(frame, 1.0)
    with pytest.raises(ValueError, match="backwards"):
        h.push(frame, 0.5)
    with pytest.raises(ValueError, match="finite"):
        h.push(frame, float("nan"))
    with pytest.raises(ValueError, match="shape"):
        h.push(np.zeros((16, 32, 3), np.uint8), 2.0)
    with pytest.raises(TypeError, match="uint8"):
        h.push(frame.astype(np.float32), 2.0)
    with pytest.raises(TypeError, match="timestamp"):
        h.push(frame, "soon")
    assert len(h) == 1


def test_offline_rejects_bad_episodes(episode):
    f, ts = episode.frames, episode.timestamps
    with pytest.raises(IndexError, match="outside the episode"):
        motion_observation(f, ts, len(f), CFG)
    bad = ts.copy()
    bad[5] = bad[3]
    with pytest.raises(ValueError, match="backwards at index 5"):
        motion_observation(f, bad, 10, CFG)
    with pytest.raises(ValueError, match="timestamps must have shape"):
        motion_observation(f, ts[:-1], 10, CFG)


def test_precompute_save_load(tmp_path, episode):
    ep = precompute_episode(episode.frames[:12], episode.timestamps[:12], CFG)
    path = ep.save(tmp_path / "ep.npz")
    back = EpisodeMotion.load(path, CFG)
    _same(back.observation(11), ep.observation(11))
    with pytest.raises(ValueError, match="computed with"):
        EpisodeMotion.load(path, MotionConfig(policy_stride=2))
    feats, iv, av = ep.descriptors()
    assert feats.shape == (12, 4, 12) and iv.shape == av.shape == (12, 4)
