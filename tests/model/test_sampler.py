"""The sampler's action-noise scale (a sampling temperature; an inference-time lever of the
competent-policy study, not in the paper): 1 is the paper's N(0, I) draw, 0 the flow's path
from the origin."""

import pytest
import torch

from dwamlib.model import ModelConfig
from dwamlib.model.sampling import draw_action_noise, draw_video_noise, sample
from dwamlib.policy import Policy

from .conftest import random_inputs, untrained_but_alive


def test_the_default_scale_is_the_papers_draw_and_a_scale_scales_the_same_draw():
    cfg = ModelConfig.tiny()
    assert cfg.action_noise_scale == 1.0
    eps = torch.randn(3, cfg.chunk, cfg.action_size, generator=torch.Generator().manual_seed(4))
    got = draw_action_noise(cfg, 3, torch.Generator().manual_seed(4))
    assert torch.equal(got, eps)
    half = ModelConfig.tiny(action_noise_scale=0.5)
    assert torch.equal(draw_action_noise(half, 3, torch.Generator().manual_seed(4)), 0.5 * eps)
    with pytest.raises(ValueError, match="action_noise_scale"):
        ModelConfig.tiny(action_noise_scale=-0.1)


def test_scale_zero_makes_the_chunk_independent_of_the_action_draw():
    cfg = ModelConfig.tiny(action_noise_scale=0.0)
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg, b=1)
    z = draw_video_noise(cfg, 1, torch.Generator().manual_seed(0))
    a = [
        sample(model, x, noise=(z, draw_action_noise(cfg, 1, torch.Generator().manual_seed(s))))
        for s in (1, 2)
    ]
    assert torch.equal(a[0].actions, a[1].actions)
    model.cfg = ModelConfig.tiny()  # at scale 1 the draw matters
    b = [
        sample(
            model, x, noise=(z, draw_action_noise(model.cfg, 1, torch.Generator().manual_seed(s)))
        )
        for s in (1, 2)
    ]
    assert not torch.allclose(b[0].actions, b[1].actions)


def test_with_sampler_changes_only_sampling_and_travels_with_the_checkpoint(tmp_path):
    policy = Policy.untrained(seed=0)
    before = {k: v.clone() for k, v in policy.model.state_dict().items()}
    assert policy.with_sampler(action_noise_scale=0.0) is policy
    assert policy.cfg.action_noise_scale == 0.0 == policy.model.cfg.action_noise_scale
    assert policy.encoder.cfg is policy.cfg
    holders = [m for m in policy.model.modules() if hasattr(m, "cfg")]
    assert len(holders) >= 3 and all(m.cfg is policy.cfg for m in holders)  # model and experts
    assert all(torch.equal(v, before[k]) for k, v in policy.model.state_dict().items())
    with pytest.raises(ValueError, match="not sampler settings"):
        policy.with_sampler(chunk=8)
    back = Policy.load(policy.save(tmp_path / "p"))
    assert back.cfg.action_noise_scale == 0.0


def test_the_shift_spaces_the_euler_steps(tmp_path):
    from dwamlib.model.flow_matching import sigma_schedule
    from dwamlib.model.sampling import ActionField

    policy = Policy.untrained(seed=0).with_sampler(shift=1.0)
    cfg, steps = policy.cfg, policy.cfg.sampling_steps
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
        policy.with_sampler(shift=0.0)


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
