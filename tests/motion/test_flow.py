"""Flow recovery, the forward-backward check and the rendering's scale invariance."""

import cv2
import numpy as np
import pytest

from dwamlib.motion import (
    MaskedFlow,
    MotionConfig,
    forward_backward_mask,
    interval_statistics,
    masked_flow,
    masked_flow_from_fields,
    render_flow,
)
from dwamlib.motion.synthetic import smooth_texture, translating_object

CFG = MotionConfig()


@pytest.mark.parametrize(
    "d", [(1.5, -0.75), (0.5, 0.25), (0.3, 0.0), (2.0, 1.0), (3.0, 0.0), (4.0, -2.0), (-2.25, 1.5)]
)
def test_recovers_known_translation(d):
    # a 36 px textured square over a static textured background; the object's interior (at least
    # half a Farneback window from its edge) must move by the known displacement
    seq = translating_object(
        np.array([[14.0, 14.0], [14.0 + d[0], 14.0 + d[1]]]), seed=1, object_size=36
    )
    m = masked_flow(seq.frames[0], seq.frames[1], CFG)
    interior = cv2.erode(seq.masks[0].astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert m.quality_valid and (interior & m.valid).sum() > 300
    est = m.flow[interior & m.valid].mean(axis=0)
    tol = np.maximum(0.05 * np.abs(d), 0.1)
    assert np.all(np.abs(est - d) <= tol), (est, d)


def test_any_input_size_is_resized_to_the_flow_grid():
    seq = translating_object(
        np.array([[28.0, 28.0], [32.0, 30.0]]), size=(128, 128), object_size=72, seed=4
    )
    m = masked_flow(seq.frames[0], seq.frames[1], CFG)
    assert m.flow.shape == (64, 64, 2) and m.valid.shape == (64, 64)
    interior = cv2.erode(seq.masks[0].astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
    interior = cv2.resize(interior.astype(np.uint8), (64, 64), interpolation=cv2.INTER_NEAREST)
    est = m.flow[interior.astype(bool) & m.valid].mean(axis=0)
    np.testing.assert_allclose(est, [2.0, 1.0], atol=0.1)  # half the displacement on the grid


def test_pixels_leaving_the_frame_are_rejected():
    big = smooth_texture(64, 80, np.random.default_rng(0))
    shift = 5  # the whole view moves 5 px to the right
    a, b = np.ascontiguousarray(big[:, 8:72]), np.ascontiguousarray(big[:, 8 - shift : 72 - shift])
    m = masked_flow(a, b, CFG)
    assert not m.valid[:, 64 - shift :].any()  # p + U(p) lies beyond the right border
    assert m.valid[8:56, 8:48].mean() > 0.95
    np.testing.assert_allclose(
        m.flow[8:56, 8:48][m.valid[8:56, 8:48]].mean(0), [shift, 0], atol=0.25
    )
    assert (m.flow[~m.valid] == 0).all()


def _occlusion_fields(dx=4, x0=20, width=16, h=32, w=64):
    """Exact flows of a square moving dx px right over a static background (hand-derived)."""
    forward = np.zeros((h, w, 2), np.float32)
    backward = np.zeros((h, w, 2), np.float32)
    forward[8:24, x0 : x0 + width, 0] = dx  # object pixels in the start frame
    backward[8:24, x0 + dx : x0 + dx + width, 0] = -dx  # object pixels in the end frame
    return forward, backward


def test_forward_backward_check_rejects_occluded_and_disoccluded_pixels():
    dx, x0, width = 4, 20, 16
    fwd, bwd = _occlusion_fields(dx, x0, width)
    ok = forward_backward_mask(fwd, bwd, CFG)
    # background in front of the object is covered in the end frame: U = 0 but V(p) = -dx
    assert not ok[8:24, x0 + width : x0 + width + dx].any()
    assert ok[8:24, x0 : x0 + width].all()  # the object itself is consistent
    assert ok[:8].all() and ok[24:].all()  # the untouched background is consistent
    # the reverse direction: background uncovered behind the object has no forward partner
    ok_rev = forward_backward_mask(bwd, fwd, CFG)
    assert not ok_rev[8:24, x0 : x0 + dx].any()
    assert ok_rev[8:24, x0 + dx : x0 + dx + width].all()


def test_forward_backward_tolerance_is_the_papers():
    h, w = 16, 16
    u = np.zeros((h, w, 2), np.float32)
    u[..., 0] = 3.0
    v = np.zeros_like(u)
    # |U + V|^2 = e^2 against 0.01 (9 + |V|^2) + 0.5: accept just inside, reject just outside
    for e, accepted in [(0.79, True), (0.81, False)]:
        v[..., 0] = -3.0 + e
        bound = 0.01 * (9 + (3.0 - e) ** 2) + 0.5
        assert (e**2 <= bound) == accepted
        assert forward_backward_mask(u, v, CFG)[:, :10].all() == accepted


def test_too_few_reliable_pixels_invalidate_the_interval():
    rng = np.random.default_rng(0)
    fwd = rng.normal(0, 5, (64, 64, 2)).astype(np.float32)
    bwd = rng.normal(0, 5, (64, 64, 2)).astype(np.float32)
    m = masked_flow_from_fields(fwd, bwd, CFG)
    assert m.reliable_fraction < 0.1 and not m.quality_valid
    assert not m.flow.any() and not m.valid.any()
    assert not render_flow(m, CFG).any() and not interval_statistics(m, CFG).any()
    # the same threshold on real frames: a 12 px pan keeps about half the pixels reliable
    big = smooth_texture(64, 160, np.random.default_rng(0), sigma=3)
    a, b = np.ascontiguousarray(big[:, 40:104]), np.ascontiguousarray(big[:, 28:92])
    frac = masked_flow(a, b, CFG).reliable_fraction
    assert 0.2 < frac < 0.8
    strict = MotionConfig(min_reliable_fraction=frac + 0.05)
    m = masked_flow(a, b, strict)
    assert not m.quality_valid and not m.flow.any()


def _real_masked(seed=3):
    seq = translating_object(np.array([[14.0, 14.0], [16.5, 13.0]]), seed=seed, object_size=30)
    return masked_flow(seq.frames[0], seq.frames[1], CFG)


@pytest.mark.parametrize("a", [0.25, 0.5, 2.0, 4.0])
def test_rendering_is_scale_invariant_while_descriptors_scale(a):
    m = _real_masked()
    r1, ra = render_flow(m, CFG), render_flow(m.scaled(a), CFG)
    assert r1.any()
    assert np.abs(r1.astype(int) - ra.astype(int)).max() <= 1
    np.testing.assert_allclose(
        interval_statistics(m.scaled(a), CFG), a * interval_statistics(m, CFG), rtol=1e-5, atol=1e-7
    )


def test_fixed_render_scale_is_not_scale_invariant():
    m = _real_masked()
    cfg = MotionConfig(render_scale=4.0)
    assert render_flow(m.scaled(0.25), cfg)[..., :].max() < render_flow(m, cfg).max()


def test_rendering_convention():
    # pure rightward flow: hue 0 (red); pure downward: 90 degrees -> hue 45 (OpenCV HSV)
    flow = np.zeros((8, 8, 2), np.float32)
    flow[:4, :, 0] = 2.0
    flow[4:, :, 1] = 1.0
    valid = np.ones((8, 8), bool)
    valid[0, 0] = False
    m = MaskedFlow(np.where(valid[..., None], flow, 0), valid, 63 / 64, True)
    rgb = render_flow(m, CFG)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    assert (rgb[0, 0] == 0).all()  # rejected pixel black
    assert tuple(rgb[1, 1]) == (255, 0, 0)  # the largest magnitude saturates value
    assert abs(int(hsv[5, 5, 0]) - 45) <= 1
    assert abs(int(hsv[5, 5, 2]) - 128) <= 1  # |U| = 1 against q = p99 = 2
    # a field with no motion renders black
    still = MaskedFlow(np.zeros((8, 8, 2), np.float32), np.ones((8, 8), bool), 1.0, True)
    assert not render_flow(still, CFG).any()


def test_statistics_over_valid_or_whole_field():
    flow = np.zeros((10, 10, 2), np.float32)
    flow[:5, :, 0] = 2.0  # 50 reliable pixels moving 2 px right, 50 rejected
    valid = np.zeros((10, 10), bool)
    valid[:5] = True
    m = MaskedFlow(flow, valid, 0.5, True)
    np.testing.assert_allclose(interval_statistics(m, CFG), [2.0, 0.0, 2.0, 2.0])
    field = interval_statistics(m, MotionConfig(statistics_over="field"))
    np.testing.assert_allclose(field, [1.0, 0.0, 1.0, 2.0])


@pytest.mark.parametrize(
    "bad,err",
    [
        (np.zeros((8, 8, 3), np.float32), TypeError),
        (np.zeros((8, 8), np.uint8), ValueError),
        (np.zeros((8, 8, 4), np.uint8), ValueError),
        ([[0]], TypeError),
    ],
)
def test_bad_frames_raise(bad, err):
    good = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(err, match="prev_rgb"):
        masked_flow(bad, good, CFG)


def test_mismatched_frames_raise():
    with pytest.raises(ValueError, match="differ in shape"):
        masked_flow(np.zeros((8, 8, 3), np.uint8), np.zeros((9, 8, 3), np.uint8), CFG)


def test_rendering_pinned_bit_for_bit_in_both_modes():
    """One field, rendered by the paper's convention (hue and value rounded) and the release's
    (``statistics_over="field"``: truncated, ``astype(uint8)``), against HSV levels written out
    by hand: angles 45.9, 100.2, 271.1 and 0 degrees, |U| / q = 0.9, 0.75, 0.402 and 0.1."""
    angles = np.deg2rad([45.9, 100.2, 271.1, 0.0])
    mags = np.array([0.9, 0.75, 0.402, 0.1]) * 2.0  # q = 2 px (a fixed rendering scale)
    flow = np.stack([mags * np.cos(angles), mags * np.sin(angles)], -1).astype(np.float32)
    flow = np.concatenate([flow, np.zeros((1, 2), np.float32)])[None]  # + one rejected pixel
    valid = np.array([[True, True, True, True, False]])
    m = MaskedFlow(flow, valid, 0.8, True)
    # hue = deg / 2, value = 255 |U| / q:
    # (22.95, 229.5), (50.1, 191.25), (135.55, 102.51), (0, 25.5)
    paper_hsv = [[23, 255, 230], [50, 255, 191], [136, 255, 103], [0, 255, 26], [0, 0, 0]]
    release_hsv = [[22, 255, 229], [50, 255, 191], [135, 255, 102], [0, 255, 25], [0, 0, 0]]
    for mode, hsv in (("valid", paper_hsv), ("field", release_hsv)):
        got = render_flow(m, MotionConfig(render_scale=2.0, statistics_over=mode))
        want = cv2.cvtColor(np.asarray([hsv], np.uint8), cv2.COLOR_HSV2RGB)
        np.testing.assert_array_equal(got, want, err_msg=mode)
    assert not np.array_equal(paper_hsv, release_hsv)  # the two conventions really differ here
