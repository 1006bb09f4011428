"""Train/serve parity: one episode window through the training batches and through a policy's
query path (the streaming motion history fed frame by frame) gives identical model inputs."""

import numpy as np
import pytest
import torch

from dwamlib.model import DynamicWAM
from dwamlib.policy import Policy


def _policy(batcher, variant):
    cfg = batcher.cfg.with_variant(variant)
    return Policy(
        DynamicWAM(cfg),
        batcher.vae,
        descriptor_stats=batcher.ds.descriptor_stats,
        state_norm=batcher.state_norm,
        action_norm=batcher.action_norm,
        motion_cfg=batcher.ds.motion_cfg,
        text_encoder=batcher.text,
        camera=batcher.ds.flow_camera,
    )


@pytest.mark.parametrize("variant", ["full", "kinematic_only", "static", "rgb_history"])
def test_a_window_gives_the_same_inputs_in_training_and_serving(batcher, variant):
    ep, _ = batcher.ds[0]
    t = min(len(ep) - 1, 23)  # every history interval inside the episode
    train_x, *_ = batcher.inputs([(0, t)], variant=variant)

    policy = _policy(batcher, variant)
    hist = policy.new_history()
    cam = ep.images[policy.camera]
    for i in range(t + 1):
        hist.push(cam[i], float(ep.time[i]))
    serve_x = policy.encoder.observation(cam[t], ep.state[t], hist.observation(), ep.instruction)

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
