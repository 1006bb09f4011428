"""Property tests: no NaN or inf ever comes out, whatever the frames and timestamps."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dwamlib.motion import (
    MotionConfig,
    MotionHistory,
    interval_statistics,
    kinematic_descriptors,
    masked_flow,
    render_flow,
)

CFG = MotionConfig(compute_size=(16, 16), history_count=2, policy_stride=1)
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 8), data=st.data())
def test_descriptors_always_finite(n, data):
    stats = data.draw(arrays(np.float64, (n, 4), elements=floats))
    t0 = data.draw(arrays(np.float64, (n,), elements=floats))
    t1 = data.draw(arrays(np.float64, (n,), elements=floats))
    valid = data.draw(arrays(bool, (n,)))
    f, iv, av = kinematic_descriptors(stats, t0, t1, valid)
    assert np.isfinite(f).all()
    assert not (av & ~iv).any()
    assert not f[~iv].any()


frames = arrays(np.uint8, st.tuples(st.integers(4, 24), st.integers(4, 24), st.just(3)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(a=frames, seed=st.integers(0, 2**16))
def test_flow_on_random_frames_is_finite(a, seed):
    b = np.random.default_rng(seed).permutation(a.reshape(-1, 3)).reshape(a.shape)
    m = masked_flow(a, b, CFG)
    assert np.isfinite(m.flow).all() and 0.0 <= m.reliable_fraction <= 1.0
    assert np.isfinite(interval_statistics(m, CFG)).all()
    assert render_flow(m, CFG).dtype == np.uint8


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    # any clock within the accepted frame gap (longer gaps are refused: seconds, not ms)
    dts=st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=8),
    seed=st.integers(0, 2**16),
)
def test_streaming_on_random_clocks_is_finite(dts, seed):
    rng = np.random.default_rng(seed)
    h = MotionHistory(CFG)
    t = 0.0
    for dt in dts:
        t += dt
        h.push(rng.integers(0, 256, (12, 12, 3), dtype=np.uint8), t)
        o = h.observation()
        assert np.isfinite(o.features).all()
