"""The video VAE (1 + 4k, causality), the Wan2.2 adapter, the text encoder, checkpoints, policy."""

import json

import numpy as np
import pytest
import torch

from dwamlib.model import CausalVideoVAE, DynamicWAM, ModelConfig, TextEncoder, VAEConfig
from dwamlib.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from dwamlib.model.inputs import Normalizer, condition_video
from dwamlib.model.vae import WanVAEAdapter, patchify, unpatchify
from dwamlib.motion import DescriptorStats, MotionHistory
from dwamlib.policy import Policy


@pytest.mark.parametrize("frames,latents", [(1, 1), (5, 2), (9, 3), (17, 5)])
def test_vae_shapes_follow_one_plus_4k(frames, latents):
    vae = CausalVideoVAE(VAEConfig()).eval()
    z = vae.encode(torch.rand(2, frames, 3, 64, 64))
    assert z.shape == (2, 16, latents, 8, 8)
    assert vae.decode(z).shape == (2, frames, 3, 64, 64)


def test_vae_rejects_other_frame_counts_and_sizes():
    vae = CausalVideoVAE(VAEConfig())
    with pytest.raises(ValueError, match="1 \\+ 4k"):
        vae.encode(torch.rand(1, 8, 3, 64, 64))
    with pytest.raises(ValueError, match="divisible"):
        vae.encode(torch.rand(1, 5, 3, 60, 64))
    with pytest.raises(ValueError, match="B, T, 3, H, W"):
        vae.encode(torch.rand(1, 3, 5, 64, 64))


def test_vae_is_causal():
    vae = CausalVideoVAE(VAEConfig()).eval()
    v = torch.rand(1, 9, 3, 64, 64)
    z = vae.encode(v)
    v2 = v.clone()
    v2[:, 5:] = torch.rand(1, 4, 3, 64, 64)  # change only the last four frames
    z2 = vae.encode(v2)
    torch.testing.assert_close(z2[:, :, :2], z[:, :, :2])  # earlier latents untouched
    assert (z2[:, :, 2] - z[:, :, 2]).abs().max() > 1e-4


def test_patchify_round_trip_and_latent_statistics():
    x = torch.randn(2, 3, 5, 8, 8)
    torch.testing.assert_close(unpatchify(patchify(x)), x)
    vae = CausalVideoVAE(VAEConfig()).eval()
    v = torch.rand(4, 5, 3, 64, 64)
    vae.fit_latent_statistics(v)
    z = vae.encode(v)
    torch.testing.assert_close(z.mean(dim=(0, 2, 3, 4)), torch.zeros(16), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(dim=(0, 2, 3, 4)), torch.ones(16), atol=1e-3, rtol=0)


def test_wan_vae_adapter_on_a_random_tiny_diffusers_vae():
    diffusers = pytest.importorskip("diffusers")
    wan = diffusers.AutoencoderKLWan(
        base_dim=8,
        z_dim=4,
        dim_mult=[1, 2],
        num_res_blocks=1,
        temperal_downsample=[True],
        latents_mean=[0.1] * 4,
        latents_std=[2.0] * 4,
    ).eval()
    adapter = WanVAEAdapter(wan)
    with torch.no_grad():
        z = adapter.encode(torch.rand(1, 5, 3, 32, 32))
        assert z.shape == (1, 4, 3, 16, 16)  # 1 + 2k frames with one temporal downsample
        out = adapter.decode(z)
    assert out.shape[0] == 1 and out.shape[2:] == (3, 32, 32)
    raw = wan.encode(torch.rand(1, 3, 1, 32, 32) * 2 - 1).latent_dist.mode()
    assert raw.shape == (1, 4, 1, 16, 16)


def test_text_encoder_embeds_and_caches(tmp_path):
    enc = TextEncoder(cache_dir=tmp_path, max_tokens=16)
    emb, mask = enc.encode(["pick up the cube", "grasp the moving toy car quickly"])
    assert emb.shape == (2, 16, 384) and mask.dtype == torch.bool
    assert 2 < mask[0].sum() < mask[1].sum() <= 16
    assert not emb[0, mask[0].sum() :].any()
    assert len(list(tmp_path.glob("*.npy"))) == 2
    fresh = TextEncoder(cache_dir=tmp_path, max_tokens=16)  # from the disk cache, no model load
    emb2, _ = fresh.encode(["pick up the cube"])
    assert fresh._model is None
    torch.testing.assert_close(emb2[0], emb[0])
    # paraphrases are closer than different tasks (mean-pooled tokens)
    a, b, c = (
        enc.token_embeddings(t).mean(0)
        for t in (
            "pick up the cube on the belt",
            "grab the block riding the conveyor",
            "catch the tennis ball rolling down the rail",
        )
    )
    cos = lambda u, v: float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))  # noqa: E731
    assert cos(a, b) > cos(a, c)
    with pytest.raises(ValueError, match="instruction"):
        enc.encode([""])


def _policy(variant="full"):
    cfg = ModelConfig.tiny(variant=variant)
    return Policy(
        DynamicWAM(cfg),
        CausalVideoVAE(cfg.vae),
        descriptor_stats=DescriptorStats(np.zeros(12), np.ones(12)),
        state_norm=Normalizer(np.arange(8), np.ones(8) * 2),
        action_norm=Normalizer(np.arange(8) * 0.1, np.ones(8) * 0.5),
    )


def test_checkpoint_round_trip_is_exact(tmp_path):
    pol = _policy()
    torch.nn.init.normal_(pol.model.action.head.weight, std=0.1)
    pol.save(tmp_path / "ckpt", extra_meta={"stage": 3, "step": 10})
    back = Policy.load(tmp_path / "ckpt")
    for k, v in pol.model.state_dict().items():
        assert torch.equal(back.model.state_dict()[k], v), k
    for k, v in pol.vae.state_dict().items():
        assert torch.equal(back.vae.state_dict()[k], v), k
    assert back.meta["stage"] == 3 and back.cfg == pol.cfg
    np.testing.assert_array_equal(back.action_norm.mean, pol.action_norm.mean)
    hist = MotionHistory()
    frame = np.zeros((64, 64, 3), np.uint8)
    for t in range(6):
        hist.push(frame, 0.05 * t)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    a = pol({"head": frame}, np.zeros(8), hist, "pick up the cube", generator=g1)
    b = back({"head": frame}, np.zeros(8), hist, "pick up the cube", generator=g2)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (16, 8)


def test_corrupted_or_mismatching_checkpoints_raise_clearly(tmp_path):
    pol = _policy()
    folder = pol.save(tmp_path / "ckpt")
    w = folder / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="weights.safetensors is damaged"):
        Policy.load(folder)
    save_checkpoint(
        tmp_path / "other",
        {"model.x": torch.zeros(2)},
        json.loads((folder / "meta.json").read_text()),
    )
    with pytest.raises(CheckpointError, match="does not fit the model"):
        Policy.load(tmp_path / "other")
    with pytest.raises(FileNotFoundError, match="checkpoint file missing"):
        load_checkpoint(tmp_path / "nothing")


def test_condition_video_per_variant():
    cur = np.full((1, 64, 64, 3), 200, np.uint8)
    flow = np.full((1, 4, 64, 64, 3), 100, np.uint8)
    full = condition_video(cur, flow, ModelConfig.tiny())
    assert full.shape == (1, 5, 3, 64, 64)
    assert full[0, 0].max() == pytest.approx(100 / 255) and full[0, 4].min() == pytest.approx(
        200 / 255
    )
    black = condition_video(cur, flow, ModelConfig.tiny(variant="kinematic_only"))
    assert black.shape == full.shape and not black[0, :4].any()
    static = condition_video(cur, flow, ModelConfig.tiny(variant="static"))
    assert static.shape == (1, 1, 3, 64, 64)


def test_condition_video_pads_to_the_vae_length_and_takes_past_frames():
    cur = np.full((1, 64, 64, 3), 200, np.uint8)
    past = np.stack([np.full((64, 64, 3), 10 * (k + 1), np.uint8) for k in range(4)])[None]
    rgb = condition_video(cur, None, ModelConfig.tiny(variant="rgb_history"), past)
    assert rgb.shape == (1, 5, 3, 64, 64)
    for k in range(4):
        np.testing.assert_allclose(rgb[0, k].numpy(), 10 * (k + 1) / 255, rtol=1e-6)
    with pytest.raises(ValueError, match="past_rgb"):
        condition_video(cur, None, ModelConfig.tiny(variant="rgb_history"))
    # K = 2: 3 frames are not 1 + 4k, two black frames lead; K = 8 encodes to 3 latents
    cfg2 = ModelConfig.tiny(history_count=2)
    assert (cfg2.condition_pad, cfg2.condition_frames, cfg2.condition_latent_frames) == (2, 5, 2)
    v = condition_video(cur, np.full((1, 2, 64, 64, 3), 100, np.uint8), cfg2)
    assert v.shape == (1, 5, 3, 64, 64) and not v[0, :2].any() and v[0, 2].min() > 0
    cfg8 = ModelConfig.tiny(history_count=8)
    assert (cfg8.condition_pad, cfg8.condition_frames, cfg8.condition_latent_frames) == (0, 9, 3)
    assert cfg8.condition_tokens == 3 * cfg8.tokens_per_latent_frame
    with pytest.raises(ValueError, match="3 latent frames"):
        ModelConfig.tiny(history_count=8, condition_latent_frames=2)
    with pytest.raises(ValueError, match="K=4"):
        condition_video(cur, np.zeros((1, 2, 64, 64, 3), np.uint8), ModelConfig.tiny())


@pytest.mark.parametrize("k", [2, 8])
def test_other_history_lengths_build_and_predict(k):
    from dwamlib.model import DynamicWAM, WAMInputs

    torch.manual_seed(0)
    cfg = ModelConfig.tiny(history_count=k)
    model = DynamicWAM(cfg).eval()
    vae = CausalVideoVAE(cfg.vae)
    video = condition_video(
        np.zeros((1, 64, 64, 3), np.uint8), np.zeros((1, k, 64, 64, 3), np.uint8), cfg
    )
    with torch.no_grad():
        cond = vae.encode(video)
    assert cond.shape[2] == cfg.condition_latent_frames
    x = WAMInputs(
        cond,
        torch.zeros(1, cfg.text_tokens, cfg.text_dim),
        torch.ones(1, cfg.text_tokens, dtype=torch.bool),
        torch.zeros(1, 8),
        torch.zeros(1, k, 12),
        torch.ones(1, k, dtype=torch.bool),
        torch.ones(1, k, dtype=torch.bool),
    )
    with torch.no_grad():
        a = model.predict(x, num_steps=2)
    assert a.shape == (1, cfg.chunk, 8) and torch.isfinite(a).all()
