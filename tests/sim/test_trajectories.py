import math

import numpy as np
import pytest

from dwamlib.sim.trajectories import Arc, Linear, Polynomial, domino_speed, domino_trajectory
from dwamlib.utils.stats import wilson_interval


def _numeric_velocity(traj, t, h=1e-5):
    return (traj.state(t + h).pos - traj.state(t - h).pos) / (2 * h)


@pytest.mark.parametrize(
    "traj",
    [
        Linear((0.5, 0, 0), (1, 1, 0), 0.05, 0.02, 0.08),
        Polynomial((0.001, -0.002, 0.04, 0.5), (0.0, 0.003, -0.03, 0.1), 0.0),
        Arc((0.5, 0.2), 0.25, 0.3, -0.05, 0.0),
    ],
)
def test_velocities_are_the_derivatives_of_positions(traj):
    for t in (0.3, 2.0, 7.5):
        np.testing.assert_allclose(traj.state(t).vel, _numeric_velocity(traj, t), atol=1e-6)


def test_linear_speed_is_capped():
    traj = Linear((0, 0, 0), (1, 0, 0), 0.02, 0.01, 0.05)
    assert np.linalg.norm(traj.state(10.0).vel) == pytest.approx(0.05)
    assert np.linalg.norm(traj.state(1.0).vel) == pytest.approx(0.03)


def test_domino_speed_distribution():
    rng = np.random.default_rng(0)
    v = np.array([domino_speed(rng, 0.1) for _ in range(4000)])
    assert v.min() >= 0.01 and v.max() <= 0.1
    assert 0.065 < np.median(v) < 0.085  # |N(0.08, 0.033)| clipped at 0.1
    assert (v == 0.1).mean() > 0.2  # the clip at c piles mass at c


@pytest.mark.parametrize("level", [1, 2, 3])
def test_domino_levels_start_where_asked_and_stay_continuous(level):
    for seed in range(10):
        traj = domino_trajectory(level, np.random.default_rng(seed), start=(0.5, 0.1))
        np.testing.assert_allclose(traj.state(0.0).pos[:2], [0.5, 0.1], atol=1e-9)
        ts = np.linspace(0, 30, 601)
        pos = traj.positions(ts)
        jumps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert jumps.max() < 0.02  # no jump between segments: under 0.4 m/s over 50 ms
    with pytest.raises(ValueError, match="level"):
        domino_trajectory(4, np.random.default_rng(0))


def test_level1_is_constant_velocity():
    traj = domino_trajectory(1, np.random.default_rng(3))
    v0, v1 = traj.state(0.0).vel, traj.state(20.0).vel
    np.testing.assert_allclose(v0, v1)
    assert 0.01 <= np.linalg.norm(v0) <= 0.1 + 1e-12


def test_wilson_interval_exact_values():
    lo, hi = wilson_interval(50, 50)
    assert lo == pytest.approx(0.92865, abs=1e-4) and hi == pytest.approx(1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-4) and hi == pytest.approx(0.76341, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(120, 120)[1] == 1.0 and wilson_interval(0, 120)[0] == 0.0  # exact
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    assert math.isclose(sum(wilson_interval(3, 10)) / 2, 0.3 + (0.5 - 0.3) * 0.2775, rel_tol=0.05)
