"""Exact descriptor values and standardisation."""

import json
import math

import numpy as np
import pytest

from dwamlib.motion import DESCRIPTOR_NAMES, DescriptorStats, kinematic_descriptors


def hand_case():
    # unequal durations, an invalid middle interval, a missing predecessor, a dt = 0 interval
    stats = np.array(
        [
            [0.5, -0.25, 0.75, 1.0],  # 0: dt 0.2, first: no predecessor
            [1.2, 0.3, 1.5, 2.0],  # 1: dt 0.3
            [9.0, 9.0, 9.0, 9.0],  # 2: flagged invalid
            [0.4, 0.4, 0.6, 0.8],  # 3: dt 0.1, predecessor invalid
            [0.0, 0.8, 0.8, 1.0],  # 4: dt 0.25
            [1.0, 1.0, 1.0, 1.0],
        ]
    )  # 5: dt 0 -> invalid
    t_start = np.array([0.0, 0.2, 0.5, 0.6, 0.7, 0.95])
    t_end = np.array([0.2, 0.5, 0.6, 0.7, 0.95, 0.95])
    valid = np.array([True, True, False, True, True, True])
    return stats, t_start, t_end, valid


def test_exact_values_on_a_hand_computed_case():
    f, iv, av = kinematic_descriptors(*hand_case())
    np.testing.assert_array_equal(iv, [True, True, False, True, True, False])
    np.testing.assert_array_equal(av, [False, True, False, False, True, False])
    expected = np.zeros((6, 12))
    # v = d / dt
    expected[0] = [0.5, -0.25, 0.75, 1.0, 0.2, 2.5, -1.25, 3.75, 5.0, 0, 0, 0]
    # centres 0.1 and 0.35: a = ((4 - 2.5) / 0.25, (1 - -1.25) / 0.25) = (6, 9)
    expected[1] = [1.2, 0.3, 1.5, 2.0, 0.3, 4.0, 1.0, 5.0, 2.0 / 0.3, 6.0, 9.0, math.sqrt(117)]
    expected[3] = [0.4, 0.4, 0.6, 0.8, 0.1, 4.0, 4.0, 6.0, 8.0, 0, 0, 0]
    # centres 0.65 and 0.825: a = ((0 - 4) / 0.175, (3.2 - 4) / 0.175)
    ax, ay = -4.0 / 0.175, -0.8 / 0.175
    expected[4] = [0.0, 0.8, 0.8, 1.0, 0.25, 0.0, 3.2, 3.2, 4.0, ax, ay, math.hypot(ax, ay)]
    np.testing.assert_allclose(f, expected, rtol=1e-6, atol=1e-6)
    assert f.dtype == np.float32 and f.shape == (6, 12)


def test_units_follow_physical_time_not_frame_counts():
    stats = np.array([[1.0, 0.0, 1.0, 1.0]] * 2)
    slow, _, _ = kinematic_descriptors(
        stats, np.array([0.0, 0.4]), np.array([0.4, 0.8]), np.array([True, True])
    )
    fast, _, _ = kinematic_descriptors(
        stats, np.array([0.0, 0.1]), np.array([0.1, 0.2]), np.array([True, True])
    )
    assert fast[1, 5] == pytest.approx(4 * slow[1, 5])  # same pixels in a quarter of the time


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="stats"):
        kinematic_descriptors(np.zeros((3, 3)), np.zeros(3), np.ones(3), np.ones(3, bool))
    with pytest.raises(ValueError, match="t_end"):
        kinematic_descriptors(np.zeros((3, 4)), np.zeros(3), np.ones(2), np.ones(3, bool))
    with pytest.raises(TypeError, match="valid"):
        kinematic_descriptors(np.zeros((3, 4)), np.zeros(3), np.ones(3), np.ones(3))


def test_non_finite_input_makes_an_interval_invalid():
    stats = np.array([[1.0, 0, 1, 1], [np.nan, 0, 1, 1], [1.0, 0, 1, 1]])
    f, iv, av = kinematic_descriptors(
        stats, np.array([0.0, 0.1, np.inf]), np.array([0.1, 0.2, 0.3]), np.ones(3, bool)
    )
    np.testing.assert_array_equal(iv, [True, False, False])
    assert not av.any() and np.isfinite(f).all() and not f[1:].any()


def test_stats_fit_standardise_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    f = rng.normal(3.0, 2.0, (500, 4, 12)).astype(np.float32)
    iv = rng.random((500, 4)) > 0.2
    av = iv & (rng.random((500, 4)) > 0.3)
    f[~iv] = 0
    f[..., 9:][~av] = 0
    s = DescriptorStats.fit(f, iv, av)
    np.testing.assert_allclose(s.mean[:9], f[iv][:, :9].mean(0), rtol=1e-5)
    np.testing.assert_allclose(s.std[9:], f[av][:, 9:].std(0), rtol=1e-5)
    assert s.count == iv.sum() and s.acceleration_count == av.sum()
    z = s.standardise(f, iv, av)
    np.testing.assert_allclose(z[iv][:, :9].mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z[av][:, 9:].std(0), 1, atol=1e-4)
    assert not z[~iv].any() and not z[..., 9:][~av].any()
    path = s.save(tmp_path / "stats.json")
    loaded = DescriptorStats.load(path)
    np.testing.assert_array_equal(loaded.mean, s.mean)
    np.testing.assert_array_equal(loaded.std, s.std)
    assert json.loads(path.read_text())["names"] == list(DESCRIPTOR_NAMES)
    np.testing.assert_allclose(s.unstandardise(z)[iv][:, :9], f[iv][:, :9], rtol=1e-4, atol=1e-4)


def test_stats_errors(tmp_path):
    with pytest.raises(ValueError, match="no valid interval"):
        DescriptorStats.fit(np.zeros((3, 12)), np.zeros(3, bool), np.zeros(3, bool))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        DescriptorStats.load(bad)
    bad.write_text(json.dumps({"mean": [0] * 12, "std": [0] * 12}))
    with pytest.raises(ValueError, match="std must be positive"):
        DescriptorStats.load(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        DescriptorStats.load(tmp_path / "missing.json")
