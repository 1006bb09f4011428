"""The sampler's settings (``SamplerConfig``, the policy's, saved with its weights): the
action-noise scale (a sampling temperature chosen on validation seeds, not in the paper: 1 is
the paper's N(0, I) draw, 0 the flow's path from the origin), the steps, the schedule's shift."""

import pytest
import torch

from dwamlib.model import ModelConfig
from dwamlib.model.sampling import SamplerConfig, draw_action_noise, draw_video_noise, sample
from dwamlib.policy import Policy

from .conftest import random_inputs, untrained_but_alive


def test_the_default_scale_is_the_papers_draw_and_a_scale_scales_the_same_draw():
    cfg = ModelConfig.tiny()
    assert SamplerConfig().action_noise_scale == 1.0
    eps = torch.randn(3, cfg.chunk, cfg.action_size, generator=torch.Generator().manual_seed(4))
    got = draw_action_noise(cfg, 3, torch.Generator().manual_seed(4))
    assert torch.equal(got, eps)
    assert torch.equal(draw_action_noise(cfg, 3, torch.Generator().manual_seed(4), 0.5), 0.5 * eps)
    for bad in (
        dict(action_noise_scale=-0.1),
        dict(sampling_steps=0),
        dict(sampling_steps=4, cached_video_steps=5),
        dict(sampling_steps=True),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SamplerConfig(**bad)


def test_scale_zero_makes_the_chunk_independent_of_the_action_draw():
    cfg = ModelConfig.tiny()
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg, b=1)
    z = draw_video_noise(cfg, 1, torch.Generator().manual_seed(0))

    def chunks(scale):
        sampler = SamplerConfig(action_noise_scale=scale)
        return [
            sample(
                model,
                x,
                noise=(z, draw_action_noise(cfg, 1, torch.Generator().manual_seed(s), scale)),
                sampler=sampler,
            ).actions
            for s in (1, 2)
        ]

    a = chunks(0.0)
    assert torch.equal(a[0], a[1])
    b = chunks(1.0)  # at scale 1 the draw matters
    assert not torch.allclose(b[0], b[1])
    # drawn by ``sample`` itself (video noise, then action noise), the scale is the sampler's
    g = torch.Generator().manual_seed(7)
    noise = (draw_video_noise(cfg, 1, g), draw_action_noise(cfg, 1, g, 0.0))
    cold = SamplerConfig(action_noise_scale=0.0)
    drawn = sample(model, x, generator=torch.Generator().manual_seed(7), sampler=cold)
    assert torch.equal(drawn.actions, sample(model, x, noise=noise).actions)


def test_with_sampler_changes_only_sampling_and_travels_with_the_checkpoint(tmp_path):
    policy = Policy.untrained(seed=0)
    before = {k: v.clone() for k, v in policy.model.state_dict().items()}
    cfg = policy.cfg
    assert policy.with_sampler(action_noise_scale=0.0) is policy
    assert policy.sampler == SamplerConfig(action_noise_scale=0.0) and policy.cfg is cfg
    assert all(torch.equal(v, before[k]) for k, v in policy.model.state_dict().items())
    with pytest.raises(ValueError, match="not sampler settings"):
        policy.with_sampler(chunk=8)
    with pytest.raises(ValueError, match="cached_video_steps"):
        policy.with_sampler(sampling_steps=1)
    back = Policy.load(policy.save(tmp_path / "p"))
    assert back.sampler == policy.sampler


def test_a_policy_saved_before_the_sampler_had_its_own_configuration_keeps_its_settings(tmp_path):
    """A checkpoint whose sampler settings lie in its model configuration (as every one saved
    before the retirement) loads with them as its sampler."""
    import json

    from dwamlib.model.checkpoint import load_checkpoint, save_checkpoint

    folder = Policy.untrained(seed=0).save(tmp_path / "p")
    tensors, meta = load_checkpoint(folder)
    meta.pop("sampler")
    meta["model"] |= dict(sampling_steps=12, cached_video_steps=3, action_noise_scale=0.5)
    save_checkpoint(tmp_path / "old", tensors, meta)
    back = Policy.load(tmp_path / "old")
    assert back.sampler == SamplerConfig(12, 3, 0.5)
    assert "sampling_steps" not in json.dumps(back.cfg.to_dict())


def test_the_shift_spaces_the_euler_steps(tmp_path):
    from dwamlib.model.flow_matching import sigma_schedule
    from dwamlib.model.sampling import ActionField

    policy = Policy.untrained(ModelConfig.tiny(variant="full", shift=1.0), seed=0)
    cfg, steps = policy.cfg, policy.sampler.sampling_steps
    x = random_inputs(cfg, 1)
    field = ActionField(policy.model, x, steps, draw_video_noise(cfg, 1))
    sig = field.sigmas.double()
    torch.testing.assert_close(sig, sigma_schedule(steps, 1.0, cfg.train_timesteps).to(sig))
    gaps = sig[:-2] - sig[1:-1]  # unshifted: equal steps from 1 down to the smallest sigma
    torch.testing.assert_close(gaps, gaps[:1].expand_as(gaps), atol=1e-6, rtol=0)
    # the paper's shift 5 crowds the steps at high noise: one step from sigma > 0.3 to < 0.03
    paper = sigma_schedule(steps, 5.0, cfg.train_timesteps)
    assert paper[-3] > 0.3 and paper[-2] < 0.03
    assert Policy.load(policy.save(tmp_path / "p")).cfg.shift == 1.0
    with pytest.raises(ValueError, match="shift"):
        ModelConfig.tiny(shift=0.0)


def test_a_held_start_travels_with_the_checkpoint(tmp_path):
    policy = Policy.untrained(seed=0)
    assert policy.hold_start == 0.0
    assert policy.with_hold_start(0.4) is policy and policy.hold_start == 0.4
    back = Policy.load(policy.save(tmp_path / "p"))
    assert back.hold_start == 0.4
    assert back.with_hold_start(0).hold_start == 0.0 and "hold_start" not in back.meta
    for bad in (-0.1, float("nan"), "1"):
        with pytest.raises(ValueError, match="hold_start"):
            policy.with_hold_start(bad)
