"""The multi-view observation (issue 15): the release's composite frame, its latent grid, the flow
stretched to the composite, and the checks that refuse a layout the data cannot feed."""

import cv2
import numpy as np
import pytest
import torch

from dwamlib.model import CausalVideoVAE, ModelConfig
from dwamlib.model.inputs import compose_views, condition_video, future_video


def _views(v: int, h: int = 64, w: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (2, v, h, w, 3), dtype=np.uint8)


def _area(frame, size):
    return cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def test_one_view_is_the_head_frame_resized():
    cfg = ModelConfig.tiny()
    views = _views(1, 128, 128)
    out = compose_views(views, cfg)
    assert out.shape == (2, 64, 64, 3) and cfg.frame_size == (64, 64)
    np.testing.assert_array_equal(out[1], _area(views[1, 0], (64, 64)))


def test_two_views_head_on_top_tile_centred_below_at_half_size():
    cfg = ModelConfig.tiny(views=("head", "wrist"))
    views = _views(2)
    out = compose_views(views, cfg)
    assert out.shape == (2, 96, 64, 3) and cfg.frame_size == (96, 64)
    np.testing.assert_array_equal(out[0, :64], views[0, 0])  # the head view, untouched
    np.testing.assert_array_equal(out[0, 64:, 16:48], _area(views[0, 1], (32, 32)))
    assert not out[:, 64:, :16].any() and not out[:, 64:, 48:].any()  # black beside the tile


def test_three_views_fill_the_row_below_the_head():
    cfg = ModelConfig.tiny(views=("head", "wrist", "side"))
    views = _views(3)
    out = compose_views(views, cfg)
    np.testing.assert_array_equal(out[1, 64:, :32], _area(views[1, 1], (32, 32)))
    np.testing.assert_array_equal(out[1, 64:, 32:], _area(views[1, 2], (32, 32)))
    assert cfg.latent_grid == (12, 8) and cfg.tokens_per_latent_frame == 24


def test_the_layout_sets_the_latent_grid_and_a_wrong_grid_is_refused():
    assert ModelConfig.tiny().latent_grid == (8, 8)
    assert ModelConfig.tiny().with_views(("head", "side")).latent_grid == (12, 8)
    assert ModelConfig.paper(views=("head", "wrist")).latent_grid == (18, 10)
    with pytest.raises(ValueError, match="12x8 latent grid"):
        ModelConfig.tiny(views=("head", "wrist"), latent_grid=(8, 8))
    with pytest.raises(ValueError, match="distinct camera names"):
        ModelConfig.tiny(views=("head", "head"))
    with pytest.raises(ValueError, match="views must be"):
        compose_views(_views(1), ModelConfig.tiny(views=("head", "wrist")))


def test_history_flow_is_stretched_to_the_composite_and_comes_before_it():
    cfg = ModelConfig.tiny(views=("head", "wrist"))
    cur = _views(2)
    flow = np.random.default_rng(1).integers(0, 256, (2, 4, 64, 64, 3), dtype=np.uint8)
    video = condition_video(cur, flow, cfg)
    assert video.shape == (2, 5, 3, 96, 64)
    want = _area(flow[0, 2], (96, 64)).astype(np.float32) / 255
    np.testing.assert_allclose(video[0, 2].permute(1, 2, 0).numpy(), want, atol=1e-6)
    comp = compose_views(cur, cfg)[0].astype(np.float32) / 255
    np.testing.assert_allclose(video[0, 4].permute(1, 2, 0).numpy(), comp, atol=1e-6)


def test_future_frames_are_composites_and_encode_to_the_grid():
    cfg = ModelConfig.tiny(views=("head", "wrist"))
    cur, fut = _views(2), np.stack([_views(2, seed=s) for s in range(4)], axis=1)
    video = future_video(cur, fut, cfg)
    assert video.shape == (2, 5, 3, 96, 64)
    z = CausalVideoVAE(cfg.vae).freeze().encode(video)
    assert tuple(z.shape[-2:]) == cfg.latent_grid


def test_single_view_composite_is_what_the_release_of_one_camera_gave():
    """The head-only layout is bit-exact with the frames the shipped policies were trained on."""
    cfg = ModelConfig.tiny()
    cur = _views(1)[:, 0]
    flow = np.zeros((2, 4, 64, 64, 3), np.uint8)
    a = condition_video(cur, flow, cfg)
    b = condition_video(cur[:, None], flow, cfg)
    assert torch.equal(a, b)
    np.testing.assert_array_equal((a[:, 4].permute(0, 2, 3, 1).numpy() * 255).round(), cur)
