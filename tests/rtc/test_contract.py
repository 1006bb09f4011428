"""The RTC contract: request threshold, prefix alignment and weights, the paper's variant."""

import numpy as np
import pytest
import torch

from dwamlib.model.flow_matching import sigma_schedule
from dwamlib.rtc import (
    EXECUTIONS,
    JOINS,
    RTCConfig,
    guidance_weight,
    guided_denoise,
    make_prefix,
    naive_denoise,
)
from tests.rtc.test_guidance import GaussianField

D = torch.float64


def test_default_contract_has_a_soft_region_at_the_papers_latency():
    rtc = RTCConfig()
    assert rtc.horizon == 16 and rtc.request_at() == 10  # H - s
    # the paper's 173.7 ms at 20 Hz: floor(3.474) + 1 = 4 actions run during inference
    prefix = make_prefix(np.ones((10, 8)), 4, rtc)
    w = prefix.weights.numpy()
    assert (w[:4] == 1).all()  # frozen: executed while the query runs
    assert ((w[4:10] > 0) & (w[4:10] < 1)).all()  # the soft region, 6 actions
    assert (np.diff(w[4:10]) < 0).all()  # decaying
    assert (w[10:] == 0).all()  # nothing planned there
    assert prefix.soft == 6 and prefix.planned == 10


def test_request_moves_earlier_only_when_the_delay_no_longer_fits():
    rtc = RTCConfig()
    assert rtc.request_at(4) == 10 and rtc.request_at(9) == 10
    assert rtc.request_at(10) == 11 and rtc.request_at(14) == 15
    assert rtc.request_at(40) == 16  # capped at the horizon
    assert RTCConfig(adaptive=False).request_at(12) == 10


def test_prefix_aligns_the_previous_plan_and_refuses_bad_input():
    rtc = RTCConfig()
    prev = np.arange(12 * 2, dtype=float).reshape(12, 2)  # more than H - s left: all kept
    p = make_prefix(prev, 3, rtc)
    assert p.planned == 12 and p.delay == 3 and p.end == 12
    np.testing.assert_array_equal(p.actions[:12], prev)
    assert (p.actions[12:] == 0).all()
    assert make_prefix(prev, 20, rtc).delay == 12  # never more frozen than planned
    assert make_prefix(np.zeros((0, 2)), 3, rtc) is None  # no old plan, nothing to join
    bad = prev.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        make_prefix(bad, 3, rtc)
    with pytest.raises(ValueError, match="guided"):
        make_prefix(prev, 3, rtc, join="blend")


def _closed_form_guided(field, noise, y, w, beta, sig):
    """Euler sampling with the guided velocity written out for an elementwise linear field:
    x0 = m + k (x - (1 - s) m), d x0 / d x = k, u' = u - g k (y - x0) w."""
    x = noise.clone()
    for i in range(len(sig) - 1):
        s = float(sig[i])
        x0 = field.x0(x, s)
        u = (x - x0) / s
        u = u - guidance_weight(s, beta) * field.k(s) * (y - x0) * w[:, None]
        x = x + (float(sig[i + 1]) - s) * u
    return x


def test_first_executed_action_is_pulled_towards_the_previous_plan():
    g = torch.Generator().manual_seed(0)
    h, a = 16, 3
    field = GaussianField(torch.randn(h, a, generator=g, dtype=D))
    noise = torch.randn(1, h, a, generator=g, dtype=D)
    y = torch.randn(1, h, a, generator=g, dtype=D) * 2
    rtc, d = RTCConfig(), 4
    p = make_prefix(y[0, : rtc.request_at()].numpy(), d, rtc)
    sig = sigma_schedule(10).to(D)
    got = guided_denoise(
        field, noise, torch.from_numpy(p.actions)[None], inference_delay=p.delay,
        prefix_end=p.end, schedule=p.schedule, max_guidance_weight=p.max_guidance_weight,
        sigmas=sig,
    )  # fmt: skip
    want = _closed_form_guided(field, noise, torch.from_numpy(p.actions)[None], p.weights.double(),
                               p.max_guidance_weight, sig)  # fmt: skip
    assert torch.allclose(got, want, atol=1e-10)
    free = naive_denoise(field, noise, sigmas=sig)
    # index d is the first action the robot executes from the new chunk
    gap = lambda x: (x[0, d] - y[0, d]).abs().mean()  # noqa: E731
    assert gap(got) < 0.5 * gap(free)
    assert torch.equal(got[:, 10:], free[:, 10:])  # the free tail is untouched


def test_paper_variant_caps_the_weight_and_guides_exactly_its_overlap():
    rtc = RTCConfig.paper()
    assert rtc.max_guidance_weight == 0.5 and rtc.overlap == 4
    assert RTCConfig.for_execution("rtc_paper") == rtc
    assert RTCConfig.for_execution("rtc") == RTCConfig.reference() == RTCConfig()
    p = make_prefix(np.ones((10, 8)), 4, rtc)
    w = p.weights.numpy()
    assert np.flatnonzero(w > 0).tolist() == list(range(8))  # d = 4 frozen + 4 overlap
    assert p.soft == 4 and ((w[4:8] > 0) & (w[4:8] < 1)).all()
    sig = sigma_schedule(10)
    assert max(guidance_weight(float(s), p.max_guidance_weight) for s in sig[:-1]) == 0.5
    # and the cap is what sampling uses: a guided chunk with beta 0.5 differs from beta 5
    g = torch.Generator().manual_seed(3)
    field = GaussianField(torch.randn(16, 2, generator=g, dtype=D))
    noise = torch.randn(1, 16, 2, generator=g, dtype=D)
    y = torch.randn(1, 16, 2, generator=g, dtype=D)

    def sample(beta):
        return guided_denoise(field, noise, y, inference_delay=4, prefix_end=p.end,
                              max_guidance_weight=beta, sigmas=sig.to(D))  # fmt: skip

    capped, full = sample(0.5), sample(5.0)
    assert torch.equal(capped[:, 8:], naive_denoise(field, noise, sigmas=sig.to(D))[:, 8:])
    err = lambda x: (x[:, :4] - y[:, :4]).abs().mean()  # noqa: E731
    assert err(full) < err(capped)  # the reference pulls harder


def test_one_enum_names_every_execution():
    assert list(EXECUTIONS) == [
        "sync", "realcore", "blend", "rtc_hard", "rtc", "rtc_paper", "rtc_fallback", "rtc_sg"
    ]  # fmt: skip
    sg = RTCConfig.for_execution("rtc_sg")
    assert sg.guidance == "identity" and RTCConfig.for_execution("rtc").guidance == "vjp"
    assert make_prefix(np.zeros((10, 8)), 4, sg).guidance == "identity"  # the query follows it
    with pytest.raises(ValueError, match="guidance"):
        RTCConfig(guidance="adjoint")
    assert set(JOINS) == set(EXECUTIONS)
    assert len(set(EXECUTIONS.values())) == len(EXECUTIONS)  # no two names for one thing
    with pytest.raises(ValueError, match="execution must be one of"):
        RTCConfig.for_execution("naive")


def test_the_fallback_is_rtc_whose_delay_must_leave_a_soft_region():
    rtc = RTCConfig.for_execution("rtc_fallback")
    assert rtc == RTCConfig(fallback=True) and not RTCConfig().fallback
    assert JOINS["rtc_fallback"] == "guided"
    # H = 16, s = 6: requested with 10 left, a delay of 9 leaves one soft action, 10 none
    assert rtc.fits(9) and not rtc.fits(10)
    assert make_prefix(np.ones((10, 8)), 9, rtc).soft == 1
    assert make_prefix(np.ones((10, 8)), 10, rtc).soft == 0
    assert RTCConfig(execution_horizon=4).fits(11) and not RTCConfig(execution_horizon=4).fits(12)
