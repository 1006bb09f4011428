"""Exact values of the recipe's schedules at their boundaries."""

import numpy as np
import pytest
import torch

from dwamlib.train.distill import alignment_map, scale_layer_map
from dwamlib.train.schedules import (
    distill_weight,
    gt_weight,
    hidden_weight,
    lambda_v,
    lr_factor,
    mixture_density,
    motion_weight,
    sample_mixture,
)


def test_distillation_weights_step_at_035_and_075():
    assert distill_weight(0.0) == 0.2 and distill_weight(0.3499) == 0.2
    assert distill_weight(0.35) == 0.1 and distill_weight(0.7499) == 0.1
    assert distill_weight(0.75) == 0.0 and distill_weight(1.0) == 0.0


def test_learning_rate_warmup_and_cosine():
    assert lr_factor(0, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(10, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, 0.1) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way: cos = 0
    assert lr_factor(100, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(500, 100, 10, 0.1) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        lr_factor(0, 0, 0, 0.1)


def test_lambda_v_anneal():
    assert lambda_v(0, 2000) == pytest.approx(0.01)
    assert lambda_v(1000, 2000) == pytest.approx(0.0055)
    assert lambda_v(2000, 2000) == pytest.approx(0.001)
    assert lambda_v(9000, 2000) == pytest.approx(0.001)


def test_sigma_dependent_weights_and_floors():
    s = torch.tensor([0.0, 0.5, 0.75, 1.0])
    g = gt_weight(s)
    assert g[0] > 0.99 and g[2] == pytest.approx(0.625) and g[3] > 0.25 and g[3] < 0.4
    assert hidden_weight(torch.tensor(0.5)) == pytest.approx(1.0)
    assert hidden_weight(torch.tensor(0.75)) == pytest.approx(0.2 + 0.8 * np.exp(-1))
    assert motion_weight(torch.tensor(0.8)) == pytest.approx(0.2 + 0.8 * np.exp(-1))
    assert hidden_weight(torch.tensor(50.0)) == pytest.approx(0.2)


def test_timestep_mixture_matches_its_density():
    s = sample_mixture(40000, torch.Generator().manual_seed(0)).numpy()
    assert s.min() > 0 and s.max() < 1
    hist, edges = np.histogram(s, bins=20, range=(0, 1), density=True)
    centres = 0.5 * (edges[1:] + edges[:-1])
    np.testing.assert_allclose(hist, mixture_density(centres), rtol=0.12, atol=0.05)
    assert abs(np.trapezoid(mixture_density(np.linspace(0, 1, 2001)), dx=1 / 2000) - 1) < 1e-3


def test_layer_maps_scale_the_papers():
    # the paper's own depths give the paper's maps back
    assert alignment_map(12, 30) == dict(
        zip(range(1, 13), (1, 2, 4, 6, 8, 11, 14, 17, 20, 23, 26, 30), strict=True)
    )
    assert scale_layer_map(((1, 1), (3, 4), (12, 30)), 12, 30) == {1: 1, 3: 4, 12: 30}
    # tiny: 4 student and 8 teacher layers
    assert scale_layer_map(((1, 1), (3, 4), (5, 8), (7, 14), (9, 20), (12, 30)), 4, 8) == {
        1: 1,
        2: 4,
        3: 5,
        4: 8,
    }
    assert scale_layer_map(((6, 11), (8, 17), (10, 23), (12, 30)), 4, 8) == {2: 3, 3: 6, 4: 8}
    assert alignment_map(4, 8)[4] == 8
