"""The DynamicWAM predictor: sizes, layout, variants, masks, caching, flow matching."""

import math

import pytest
import torch

from dwamlib.model import VARIANTS, DynamicWAM, ModelConfig, parameter_counts, rope_split
from dwamlib.model.blocks import RMSNorm
from dwamlib.model.flow_matching import add_noise, sample_sigmas, shift_sigma, sigma_schedule
from dwamlib.model.rope import apply_rope, rope_angles
from tests.model.conftest import random_inputs, untrained_but_alive


def test_paper_configuration_counts_the_papers_parameters():
    with torch.device("meta"):
        model = DynamicWAM(ModelConfig.paper())
    counts = parameter_counts(model)
    print({k: f"{v / 1e6:.2f}M" for k, v in counts.items()})
    assert counts["video_expert"] == pytest.approx(849.2e6, rel=0.05)
    assert counts["action_expert"] == pytest.approx(139.6e6, rel=0.05)
    assert counts["video_block"] == pytest.approx(67.2e6, rel=0.01)
    assert counts["total"] == pytest.approx(988.8e6, rel=0.05)
    assert counts["kinematic_module"] > 0


def test_rope_split_and_relative_positions():
    assert rope_split(128) == (44, 42, 42)
    assert sum(rope_split(32)) == 32
    # RoPE makes q.k depend only on the position difference
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 1, 1, 32, generator=g), torch.randn(1, 1, 1, 32, generator=g)
    ang = rope_angles((6, 4, 4), 32)

    def score(i, j):
        return (apply_rope(q, ang[i : i + 1]) * apply_rope(k, ang[j : j + 1])).sum()

    # token index = t * 16 + h * 4 + w: shift both by one frame, and by one row
    assert score(0, 5) == pytest.approx(score(16, 21).item(), abs=1e-5)
    assert score(1, 7) == pytest.approx(score(5, 11).item(), abs=1e-5)
    assert score(0, 5) != pytest.approx(score(0, 6).item(), abs=1e-3)


def test_schedule_hand_values():
    sig = sigma_schedule(10)
    assert sig.shape == (11,) and sig[0] == 1.0 and sig[-1] == 0.0
    assert torch.all(sig[1:] < sig[:-1])
    t1 = 1 - (1 - shift_sigma(1e-3)) / 9  # the second unshifted step
    assert sig[1].item() == pytest.approx(5 * t1 / (1 + 4 * t1), abs=1e-6)
    assert sig[1].item() == pytest.approx(0.97574, abs=1e-4)
    assert sig[9].item() == pytest.approx(0.024414, abs=1e-5)
    assert shift_sigma(0.5) == pytest.approx(2.5 / 3.0)
    s = sample_sigmas(10000, generator=torch.Generator().manual_seed(0))
    assert s.min() > 0 and s.max() <= 1 and s.mean() > 0.6  # the shift pushes towards noise


def test_schedule_matches_diffusers():
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    for n in (4, 10, 50):
        sched.set_timesteps(n)
        torch.testing.assert_close(sigma_schedule(n), sched.sigmas.float(), atol=1e-6, rtol=0)


def test_noising_convention():
    x, eps = torch.ones(3, 2), torch.zeros(3, 2)
    out = add_noise(x, eps, torch.tensor([0.0, 0.25, 1.0]))
    torch.testing.assert_close(out[:, 0], torch.tensor([1.0, 0.75, 0.0]))


@pytest.mark.parametrize("preset", ["tiny", "teacher_tiny"])
@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes_for_every_preset_and_variant(preset, variant):
    cfg = getattr(ModelConfig, preset)(variant=variant)
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg)
    fut = torch.randn(2, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
    out = model(
        x,
        fut,
        torch.rand(2),
        torch.randn(2, cfg.chunk, cfg.action_size),
        torch.rand(2),
        return_kv=True,
    )
    assert out.u_video.shape == fut.shape
    assert out.u_action.shape == (2, cfg.chunk, cfg.action_size)
    assert len(out.video_kv) == cfg.video_layers
    k = out.video_kv[0][0]
    assert k.shape == (2, cfg.heads, cfg.condition_tokens + cfg.future_tokens, cfg.head_dim)
    expected_tokens = (
        1
        + cfg.chunk
        + (cfg.history_count if variant in ("kinematic_only", "full") else 0)
        + cfg.registers
    )
    assert cfg.action_tokens == expected_tokens
    from dwamlib.model.sampling import sample

    pred = sample(model, x)
    assert pred.actions.shape == (2, cfg.chunk, cfg.action_size) and pred.video.shape == fut.shape


def test_paper_shapes_on_the_meta_device():
    cfg = ModelConfig.paper()
    assert cfg.tokens_per_latent_frame == 30 and cfg.future_tokens == 60
    assert cfg.action_tokens == 25  # 1 state + 16 actions + 4 kinematic + 4 registers
    with torch.device("meta"):
        model = DynamicWAM(cfg)
        x = random_inputs(cfg)
        fut = torch.randn(2, 48, 2, 12, 10)
        out = model(x, fut, torch.rand(2), torch.randn(2, 16, 8), torch.rand(2))
    assert tuple(out.u_video.shape) == (2, 48, 2, 12, 10)
    assert tuple(out.u_action.shape) == (2, 16, 8)


@pytest.mark.parametrize(
    "variant,affected",
    [("static", False), ("flow_only", False), ("kinematic_only", True), ("full", True)],
)
def test_descriptors_change_actions_only_with_kinematic_tokens(variant, affected):
    cfg = ModelConfig.tiny(variant=variant)
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg)
    g = torch.Generator().manual_seed(3)
    noise = (torch.randn(2, 16, 1, 8, 8, generator=g), torch.randn(2, 16, 8, generator=g))
    a = model.predict(x, noise=noise)
    x.features = x.features + 2.0
    b = model.predict(x, noise=noise)
    changed = (a - b).abs().max().item()
    assert (changed > 1e-4) == affected, changed


def test_invalid_embeddings_are_used_exactly_where_the_masks_say():
    cfg = ModelConfig.tiny()
    kin = DynamicWAM(cfg).action.kinematic
    f = torch.randn(1, 4, 12)
    iv = torch.tensor([[False, True, True, True]])
    av = torch.tensor([[False, False, True, True]])
    tok = kin(f, iv, av)
    pos = kin.position
    # interval 0 invalid: exactly the invalid-interval embedding (+ position)
    torch.testing.assert_close(tok[0, 0], kin.invalid_interval + pos[0])
    # interval 1 valid without acceleration: MLP of features with zeroed acceleration + marker
    f1 = f[0, 1].clone()
    f1[9:] = 0
    torch.testing.assert_close(tok[0, 1], kin.mlp(f1) + kin.invalid_acceleration + pos[1])
    # intervals 2, 3 fully valid: no invalid embedding at all
    torch.testing.assert_close(tok[0, 2:], kin.mlp(f[0, 2:]) + pos[2:])
    # the features of an invalid interval and the acceleration of a masked one are ignored
    f2 = f.clone()
    f2[0, 0] = 100.0
    f2[0, 1, 9:] = 100.0
    torch.testing.assert_close(kin(f2, iv, av), tok)


def test_readout_takes_only_state_and_action_positions():
    cfg = ModelConfig.tiny()
    model = untrained_but_alive(cfg)
    h = torch.randn(2, cfg.action_tokens, cfg.action_dim)
    e = torch.randn(2, cfg.action_tokens, cfg.action_dim)
    out = model.action.decode(h, e)
    h2, e2 = h.clone(), e.clone()
    h2[:, 1 + cfg.chunk :] = 1e3  # kinematic and register positions
    e2[:, 1 + cfg.chunk :] = -1e3
    torch.testing.assert_close(model.action.decode(h2, e2), out)
    h3 = h.clone()
    h3[:, 0] += 1.0  # the state position is read
    assert (model.action.decode(h3, e) - out).abs().max() > 1e-6


def test_joint_attention_couples_both_streams():
    cfg = ModelConfig.tiny()
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg)
    fut = torch.randn(2, 16, 1, 8, 8)
    acts, s = torch.randn(2, 16, 8), torch.full((2,), 0.5)
    base = model(x, fut, s, acts, s)
    other = model(x, fut, s, acts + 1.0, s)
    assert (base.u_video - other.u_video).abs().max() > 1e-5  # video queries see actions
    x.text = x.text + 1.0  # text reaches the actions only through the video stream
    assert (model(x, fut, s, acts, s).u_action - base.u_action).abs().max() > 1e-6


def test_cached_inference_equals_its_uncached_reference():
    cfg = ModelConfig.tiny()
    model = untrained_but_alive(cfg)
    x = random_inputs(cfg)
    g = torch.Generator().manual_seed(5)
    noise = (torch.randn(2, 16, 1, 8, 8, generator=g), torch.randn(2, 16, 8, generator=g))
    cached = model.predict(x, noise=noise, cache=True)
    reference = model.predict(x, noise=noise, cache=False)
    torch.testing.assert_close(cached, reference, atol=1e-5, rtol=0)
    full = model.predict(x, noise=noise, video_every_step=True)
    assert (full - cached).abs().max() > 1e-7  # the approximation is not the full procedure


def test_loss_falls_on_a_fixed_batch():
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    model = DynamicWAM(cfg)
    x = random_inputs(cfg)
    fut, acts = torch.randn(2, 16, 1, 8, 8), torch.randn(2, 16, 8)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for i in range(60):
        g = torch.Generator().manual_seed(i % 4)
        loss = model.loss(x, fut, acts, generator=g)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-8:]) / 8 < 0.6 * sum(losses[:8]) / 8


def test_config_rejects_impossible_values():
    with pytest.raises(ValueError, match="action_layers"):
        ModelConfig.tiny(action_layers=3)
    with pytest.raises(ValueError, match="variant"):
        ModelConfig.tiny(variant="half")
    with pytest.raises(ValueError, match="video_dim"):
        ModelConfig.tiny(video_dim=100)
    cfg = ModelConfig.tiny(variant="flow_only")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_rmsnorm_value():
    n = RMSNorm(4)
    x = torch.tensor([[1.0, -1.0, 1.0, -1.0]]) * 3
    torch.testing.assert_close(n(x), torch.tensor([[1.0, -1.0, 1.0, -1.0]]), atol=1e-5, rtol=0)
    assert math.isclose(n.eps, 1e-6)


@pytest.mark.gpu
def test_paper_configuration_runs_in_bf16_on_a_gpu():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    cfg = ModelConfig.paper()
    model = DynamicWAM(cfg).cuda().to(torch.bfloat16).eval()
    x = random_inputs(cfg)
    for f in ("cond_latents", "text", "state", "features"):
        setattr(x, f, getattr(x, f).cuda().to(torch.bfloat16))
    for f in ("text_mask", "interval_valid", "acceleration_valid"):
        setattr(x, f, getattr(x, f).cuda())
    with torch.no_grad():
        a = model.predict(x)
    assert a.shape == (2, 16, 8)


def test_presets_are_read_through_the_registry():
    from dwamlib.model.config import DEFAULT_PRESET, PRESETS, get_preset, trainable_presets
    from dwamlib.train.pipeline import PipelineConfig, trainable_preset

    assert PipelineConfig().preset == DEFAULT_PRESET in trainable_presets()
    for name in trainable_presets():  # a teacher shares its student's latent space and text
        p = get_preset(name)
        s, t = p.config(), p.teacher_config()
        assert (s.latent_channels, s.latent_grid, s.text_dim) == (
            t.latent_channels,
            t.latent_grid,
            t.text_dim,
        )
        assert t.video_dim > s.video_dim
    assert get_preset("paper").config() == ModelConfig.paper() and "paper" in PRESETS
    with pytest.raises(ValueError, match="cannot be trained here"):
        trainable_preset("paper")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        get_preset("huge")
