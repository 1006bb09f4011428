"""Train/serve parity: one episode window through the training batches and through a policy's
query path (the streaming motion history fed frame by frame) gives identical model inputs."""

import numpy as np
import pytest
import torch

from dwamlib.dataset import DemoDataset
from dwamlib.model import DynamicWAM
from dwamlib.train.data import LatentBatcher


def _policy(batcher, variant):
    return batcher.policy(DynamicWAM(batcher.cfg.with_variant(variant)))


@pytest.fixture(scope="module")
def side_batcher(batcher):
    """The same data on the two-view layout (head on top, the side camera tiled below)."""
    return LatentBatcher(batcher.ds, batcher.vae, batcher.cfg.with_views(("head", "side")))


@pytest.mark.parametrize(
    "variant,views",
    [
        ("full", "head"),
        ("kinematic_only", "head"),
        ("static", "head"),
        ("rgb_history", "head"),
        ("full", "head,side"),
        ("static", "head,side"),
    ],
)
def test_a_window_gives_the_same_inputs_in_training_and_serving(
    batcher, side_batcher, variant, views
):
    batcher = side_batcher if views == "head,side" else batcher
    ep, _ = batcher.ds[0]
    t = min(len(ep) - 1, 23)  # every history interval inside the episode
    train_x, *_ = batcher.inputs([(0, t)], variant=variant)

    policy = _policy(batcher, variant)
    assert policy.cameras == tuple(views.split(","))
    hist = policy.new_history()
    cam = ep.images[policy.camera]
    for i in range(t + 1):
        hist.push(cam[i], float(ep.time[i]))
    frames = {c: ep.images[c][t] for c in policy.cameras}
    serve_x = policy.encoder.observation(frames, ep.state[t], hist.observation(), ep.instruction)

    for name in (
        "cond_latents",
        "text",
        "text_mask",
        "state",
        "features",
        "interval_valid",
        "acceleration_valid",
    ):
        a, b = getattr(train_x, name), getattr(serve_x, name)
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert torch.equal(a, b), (
            f"{name} differs: max {float((a.float() - b.float()).abs().max())}"
        )
    assert bool(train_x.interval_valid.all())  # the window really exercised the history
    assert train_x.cond_latents.shape[-2:] == batcher.cfg.latent_grid


def test_a_layout_the_data_cannot_feed_is_refused(batcher):
    with pytest.raises(ValueError, match=r"also needs \['wrist'\].*--cameras head,side,wrist"):
        LatentBatcher(batcher.ds, batcher.vae, batcher.cfg.with_views(("head", "wrist")))
    with pytest.raises(ValueError, match="not .* flow camera 'head'"):
        LatentBatcher(batcher.ds, batcher.vae, batcher.cfg.with_views(("side", "head")))


def test_the_two_view_layout_sees_the_side_camera(side_batcher):
    """The composite's lower row carries the side view: change it and the latents change."""
    ds = side_batcher.ds
    ep, _ = ds[0]
    policy = _policy(side_batcher, "static")
    frames = {c: ep.images[c][10] for c in policy.cameras}
    hist = policy.new_history()
    hist.push(frames["head"], 0.0)
    motion = hist.observation()
    a = policy.encoder.query_condition(frames, motion)
    b = policy.encoder.query_condition({**frames, "side": 255 - frames["side"]}, motion)
    assert not torch.allclose(a, b)
    assert DemoDataset(ds.root).manifest["cameras"] == ["head", "side"]


def test_the_parity_test_can_fail(batcher):
    """A state off by one step of the episode is not the same input."""
    ep, _ = batcher.ds[0]
    t = min(len(ep) - 1, 23)
    train_x, *_ = batcher.inputs([(0, t)])
    policy = _policy(batcher, "full")
    hist = policy.new_history()
    cam = ep.images[policy.camera]
    for i in range(t + 1):
        hist.push(cam[i], float(ep.time[i]))
    other = policy.encoder.observation(cam[t], ep.state[t - 1], hist.observation(), ep.instruction)
    assert not torch.equal(train_x.state, other.state)
    assert np.allclose(train_x.cond_latents.numpy(), other.cond_latents.numpy())
