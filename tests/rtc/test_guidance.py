"""RTC guided inpainting against closed forms on linear velocity fields."""

import math

import numpy as np
import pytest
import torch

from dwamlib.model.flow_matching import sigma_schedule
from dwamlib.rtc import (
    RTCConfig,
    blend_chunks,
    guidance_weight,
    guided_denoise,
    guided_step_velocity,
    hard_masked_denoise,
    naive_denoise,
    prefix_weights,
)

D = torch.float64


def test_linear_prefix_weights_exact():
    w = prefix_weights(2, 6, 10, "linear")
    assert torch.allclose(
        w, torch.tensor([1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0], dtype=torch.float32), atol=1e-7
    )


def test_exp_ones_zeros_prefix_weights():
    lin = prefix_weights(2, 6, 10, "linear").double()
    exp = prefix_weights(2, 6, 10, "exp").double()
    ref = lin * (torch.exp(lin) - 1) / (math.e - 1)
    assert torch.allclose(exp, ref, atol=1e-7)
    assert exp[2] == pytest.approx(0.8 * (math.exp(0.8) - 1) / (math.e - 1), abs=1e-7)
    assert prefix_weights(2, 6, 10, "ones").tolist() == [1] * 6 + [0] * 4
    assert prefix_weights(2, 6, 10, "zeros").tolist() == [1, 1] + [0] * 8
    with pytest.raises(ValueError, match="schedule"):
        prefix_weights(2, 6, 10, "cosine")
    with pytest.raises(ValueError, match="end <= total"):
        prefix_weights(2, 12, 10)


def test_guidance_weight_formula_and_clip():
    assert guidance_weight(1.0, 5.0) == 5.0  # t = 0: not finite -> beta
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0)  # (1-t)/t * (t^2+(1-t)^2)/(1-t)^2
    t = 0.3
    raw = (1 - t) / t * (t**2 + (1 - t) ** 2) / (1 - t) ** 2
    assert guidance_weight(1 - t, 100.0) == pytest.approx(raw)
    assert guidance_weight(1 - t, 1.0) == 1.0  # clipped at max_guidance_weight
    assert guidance_weight(0.01, 5.0) == 5.0  # near the data the raw weight explodes


class GaussianField:
    """The exact flow-matching velocity for data ~ N(m, s^2) elementwise (linear in x)."""

    def __init__(self, m, s=1.0):
        self.m, self.s = m, s

    def k(self, sigma):
        s2 = self.s**2
        return (1 - sigma) * s2 / ((1 - sigma) ** 2 * s2 + sigma**2)

    def x0(self, x, sigma):
        return self.m + self.k(sigma) * (x - (1 - sigma) * self.m)

    def __call__(self, x, sigma):
        return (x - self.x0(x, sigma)) / sigma


def _setup(h=10, a=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(h, a, generator=g, dtype=D)
    noise = torch.randn(1, h, a, generator=g, dtype=D)
    y = torch.randn(1, h, a, generator=g, dtype=D) * 2
    return GaussianField(m), noise, y


def test_guided_step_equals_closed_form_correction():
    field, _, y = _setup()
    w = prefix_weights(2, 6, 10, "linear").double()
    g = torch.Generator().manual_seed(1)
    for sigma in (0.97, 0.6, 0.3, 0.05):
        x = torch.randn(1, 10, 3, generator=g, dtype=D)
        s = torch.tensor(sigma, dtype=D)
        got = guided_step_velocity(field, x, s, y, w, max_guidance_weight=5.0)
        err = (y - field.x0(x, sigma)) * w[:, None]
        want = field(x, sigma) - guidance_weight(sigma, 5.0) * field.k(sigma) * err
        assert torch.allclose(got, want, atol=1e-10), sigma


def test_correction_is_the_true_vjp_not_the_identity():
    """A field mixing the actions in time: J = I - sigma A, so the correction is J^T e."""
    h, a = 6, 2
    g = torch.Generator().manual_seed(2)
    mix = torch.randn(h, h, generator=g, dtype=D) * 0.5
    b = torch.randn(h, a, generator=g, dtype=D)

    def field(x, sigma):
        return torch.einsum("ij,bja->bia", mix, x) + b

    x, y = torch.randn(1, h, a, generator=g, dtype=D), torch.randn(1, h, a, generator=g, dtype=D)
    w = prefix_weights(2, 4, h, "linear").double()
    sigma = 0.4
    got = guided_step_velocity(
        field, x, torch.tensor(sigma, dtype=D), y, w, max_guidance_weight=1.5
    )
    x0 = x - sigma * field(x, sigma)
    e = (y - x0) * w[:, None]
    jac_t = (torch.eye(h, dtype=D) - sigma * mix).T
    want = field(x, sigma) - 1.5 * torch.einsum("ij,bja->bia", jac_t, e)
    assert torch.allclose(got, want, atol=1e-10)
    identity = field(x, sigma) - 1.5 * e
    assert (got - identity).abs().max() > 0.1  # the approximation would differ
    # the stop-gradient mode is exactly that approximation: the correction without J^T
    sg = guided_step_velocity(
        field, x, torch.tensor(sigma, dtype=D), y, w, max_guidance_weight=1.5,
        guidance="identity",
    )  # fmt: skip
    assert torch.allclose(sg, identity, atol=1e-12) and not sg.requires_grad


def test_stop_gradient_guidance_runs_no_backward_and_still_pulls_the_prefix():
    field, noise, y = _setup()
    sig = sigma_schedule(10)
    calls = []

    def counted(x, sigma):
        calls.append(x.requires_grad or torch.is_grad_enabled())
        return field(x, sigma)

    free = naive_denoise(field, noise, sigmas=sig)
    sg = guided_denoise(
        counted, noise, y, inference_delay=2, prefix_end=6, sigmas=sig, guidance="identity"
    )
    assert len(calls) == 10 and not any(calls)  # one forward per step, no autograd
    assert torch.equal(sg[:, 6:], free[:, 6:])  # the free tail as without guidance
    assert (sg[:, :2] - y[:, :2]).abs().mean() < 0.2 * (free[:, :2] - y[:, :2]).abs().mean()
    with pytest.raises(ValueError, match="guidance must be one of"):
        guided_denoise(field, noise, y, inference_delay=2, prefix_end=6, sigmas=sig,
                       guidance="adjoint")  # fmt: skip


def test_guided_denoise_pulls_the_prefix_and_leaves_the_tail():
    field, noise, y = _setup()
    sig = sigma_schedule(10)
    free = naive_denoise(field, noise, sigmas=sig)
    guided = guided_denoise(
        field, noise, y, inference_delay=2, prefix_end=6, sigmas=sig, schedule="exp"
    )
    # the tail (weight 0, elementwise field) is sampled exactly as without guidance
    assert torch.equal(guided[:, 6:], free[:, 6:])
    err_free = (free[:, :2] - y[:, :2]).abs().mean()
    err_guided = (guided[:, :2] - y[:, :2]).abs().mean()
    assert err_guided < 0.2 * err_free
    # the overlap is pulled part of the way
    mid_free = (free[:, 2:6] - y[:, 2:6]).abs().mean()
    assert (guided[:, 2:6] - y[:, 2:6]).abs().mean() < mid_free


def test_hard_masking_ends_on_the_previous_chunk():
    field, noise, y = _setup()
    out = hard_masked_denoise(field, noise, y, inference_delay=3, num_steps=10)
    assert torch.allclose(out[:, :3], y[:, :3], atol=1e-12)
    with pytest.raises(ValueError, match="prev_chunk"):
        guided_denoise(field, noise, y[:, :4], inference_delay=2, prefix_end=6, num_steps=10)


def test_blend_chunks_paper_weights():
    old, new = np.ones((3, 2)), np.zeros((16, 2))
    out = blend_chunks(old, new, overlap=4, max_weight=0.5)
    assert out[:4, 0].tolist() == [0.5, 0.375, 0.25, 0.0]  # only 3 old actions overlap
    assert (out[3:] == 0).all()


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(inference_delay=9), "execution_horizon"),
        (dict(execution_horizon=1, inference_delay=2), "execution_horizon"),
        (dict(schedule="cos"), "schedule"),
        (dict(max_guidance_weight=0), "max_guidance_weight"),
        (dict(overlap=0), "overlap"),
        (dict(blend_max_weight=2), "blend_max_weight"),
    ],
)
def test_rtc_config_validation(kw, field):
    with pytest.raises(ValueError, match=f"RTCConfig.{field}"):
        RTCConfig(**kw)
    assert RTCConfig().execution_horizon == 6
