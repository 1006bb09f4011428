"""What moved out of the notebooks: the pretrained-policy lookup, the expert rollout into a
motion history and the kinematic-token attention map."""

import numpy as np
import pytest

from dwamlib.model import ModelConfig
from dwamlib.policy import Policy, pretrained_candidates
from dwamlib.sim.expert import expert_history
from dwamlib.viz.attention import flow_magnitude, kinematic_attention, upsample


def test_load_pretrained_prefers_dwam_policy_and_falls_back_to_untrained(tmp_path, monkeypatch):
    folder = Policy.untrained(seed=3).save(tmp_path / "mine")
    monkeypatch.setenv("DWAM_POLICY", str(folder))
    assert pretrained_candidates()[0] == folder
    p = Policy.load_pretrained()
    assert p.source == str(folder) and str(folder) in p.describe()
    monkeypatch.setenv("DWAM_POLICY", str(tmp_path / "missing"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="no trained 'rgb_history' policy"):
        Policy.load_pretrained("rgb_history", untrained_fallback=False)  # none is shipped
    import dwamlib.policy as policy_module

    monkeypatch.setattr(policy_module, "pretrained_candidates", lambda v: [tmp_path / "none"])
    fallback = Policy.load_pretrained("static")
    assert fallback.source is None and fallback.meta["untrained"]
    assert fallback.cfg.variant == "static" and "UNTRAINED" in fallback.describe()


def test_expert_history_is_the_streamed_episode():
    obs, hist = expert_history("line_cube", 10_000, 24)
    assert obs.time == pytest.approx(24 * 0.05)
    m = hist.observation()
    assert m.interval_valid.all()  # 24 steps hold four full intervals of Delta = 4 (K = 4)
    assert m.features[:, 7].max() > 0  # the carrier moved: a non-zero mean speed


@pytest.fixture(scope="module")
def untrained():
    return Policy.untrained(ModelConfig.tiny(variant="full"), seed=0)


def test_kinematic_attention_is_a_distribution_that_depends_on_the_image(untrained):
    obs, hist = expert_history("tt_cube", 10_000, 24, untrained.new_history())
    m = hist.observation()
    a = kinematic_attention(untrained, obs.images["head"], obs.state, m, obs.instruction)
    cfg = untrained.cfg
    assert a.shape == (cfg.condition_latent_frames, 4, 4)
    assert (a >= 0).all() and a.sum() == pytest.approx(1.0, abs=1e-5)
    dark = kinematic_attention(untrained, obs.images["head"] // 4, obs.state, m, obs.instruction)
    assert not np.allclose(a, dark)
    up = upsample(a[-1], (64, 64))
    assert up.shape == (64, 64) and up.max() == pytest.approx(1.0)
    assert flow_magnitude(m).shape == (64, 64)


def test_kinematic_attention_needs_kinematic_tokens():
    static = Policy.untrained(ModelConfig.tiny(variant="static"), seed=0)
    obs, hist = expert_history("line_cube", 10_000, 8, static.new_history())
    with pytest.raises(ValueError, match="no kinematic tokens"):
        kinematic_attention(static, obs.images["head"], obs.state, hist.observation(), "x")


def test_shift_crop_is_a_crop_of_the_edge_padded_frames_in_any_dtype():
    import torch
    import torch.nn.functional as F

    from dwamlib.utils.augment import shift_crop

    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (5, 2, 3, 12, 10), generator=g, dtype=torch.uint8)
    dy, dx = torch.tensor([0, 6, 3, 1, 6]), torch.tensor([6, 0, 3, 5, 2])
    padded = F.pad(img.float().reshape(5, 6, 12, 10), (3,) * 4, mode="replicate")
    want = torch.stack(
        [padded[i, :, y : y + 12, x : x + 10] for i, (y, x) in enumerate(zip(dy, dx, strict=True))]
    )
    got = shift_crop(img, dy, dx, 3)
    assert got.dtype == torch.uint8 and got.shape == img.shape
    torch.testing.assert_close(got.float(), want.reshape(img.shape), rtol=0, atol=0)
    # the centre offset is the frame itself, and a float frame is cropped the same
    assert torch.equal(shift_crop(img, torch.full((5,), 3), torch.full((5,), 3), 3), img)
    assert torch.equal(shift_crop(img.float() / 255, dy, dx, 3), got.float() / 255)
