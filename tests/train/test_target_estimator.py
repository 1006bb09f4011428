"""The target estimator (a deviation from the paper; docs/levers.md): a small net that
estimates the target's state relative to the grip point from the current frame and the
variant's motion channels, read by the action expert's state token."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from dwamlib.model import DynamicWAM
from dwamlib.model.config import ESTIMATE_FIELDS, LEVER_COMMIT, ModelConfig
from dwamlib.model.dynamicwam import draw_noise
from dwamlib.policy import InferenceConfig
from dwamlib.train.data import LatentBatcher


@pytest.fixture(scope="module")
def est_batcher(batcher):
    return LatentBatcher(batcher.ds, batcher.vae, replace(batcher.cfg, estimator="motion"))


def fit_on_one_batch(batcher, steps: int = 40):
    """A fresh model's action expert trained on one batch with the estimator's loss at weight
    1: (the model, the estimator's loss per step)."""
    torch.manual_seed(0)
    model = DynamicWAM(batcher.cfg)
    items = batcher.step_items(0, 8)
    x, fut, act, mask = batcher.inputs(items)
    target = batcher.target_states(items)
    opt = torch.optim.AdamW(model.action.parameters(), 1e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        out = model.loss(
            x, fut, act, mask, lambda_v=0.0, generator=g, target=target, lambda_estimate=1.0
        )
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["estimate"].detach()))
    return model, losses


def test_no_estimator_by_default(batcher):
    model = DynamicWAM(batcher.cfg)
    assert model.action.target_estimator is None
    assert not any("target" in k for k in model.state_dict())
    x, fut, act, mask = batcher.inputs([(0, 5)])
    with pytest.raises(ValueError, match="no target estimator"):
        model.loss(x, fut, act, mask, target=torch.zeros(1, 6))
    with pytest.raises(ValueError, match="estimator"):
        ModelConfig.tiny(estimator="latents")


def test_targets_are_the_recorded_relative_state_standardised(est_batcher):
    ep, _ = est_batcher.ds[1]
    got = est_batcher.target_states([(1, 7), (1, 20)])
    p = ep.privileged
    raw = np.stack([np.r_[p[t, 0:3] - p[t, 9:12], p[t, 3:6]] for t in (7, 20)])
    want = (raw - est_batcher.target_norm.mean) / est_batcher.target_norm.std
    assert got.shape == (2, len(ESTIMATE_FIELDS))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)
    assert np.linalg.norm(raw[0, :2]) > np.linalg.norm(raw[1, :2])  # the hand closes in


def test_a_policy_that_gains_the_estimator_acts_as_before(batcher, est_batcher):
    torch.manual_seed(0)
    base = DynamicWAM(batcher.cfg).eval()
    torch.nn.init.normal_(base.action.head.weight, std=0.2)
    grown = DynamicWAM(est_batcher.cfg).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing
    assert all(k.startswith(("action.target_estimator.", "action.target_in.")) for k in missing)
    x, fut, act, _ = est_batcher.inputs([(0, 5), (1, 9)])
    s = torch.full((2,), 0.5)
    a = base(x, fut, s, act, s)
    b = grown(x, fut, s, act, s)
    assert torch.equal(a.u_action, b.u_action) and a.estimate is None
    assert b.estimate.shape == (2, len(ESTIMATE_FIELDS))


def test_the_estimate_learns_then_reads_the_frames_and_moves_the_actions(est_batcher, tmp_path):
    model, losses = fit_on_one_batch(est_batcher)
    assert losses[-1] < 0.3 * losses[0]
    assert model.action.target_in.weight.abs().sum() > 0  # the action loss taught the token
    model.eval()
    x, fut, act, _ = est_batcher.inputs([(0, 5), (1, 9)])
    s = torch.full((2,), 0.5)
    out = model(x, fut, s, act, s)
    flipped = type(x)(**{**x.__dict__, "image": x.image.flip(-1)})
    assert not torch.allclose(model(flipped, fut, s, act, s).estimate, out.estimate)
    with pytest.raises(ValueError, match="pixels"):
        model(type(x)(**{**x.__dict__, "image": None}), fut, s, act, s)
    policy = est_batcher.policy(model)
    back = type(policy).load(policy.save(tmp_path / "p"))
    assert back.cfg.estimator == "motion" and "target_norm" in back.meta
    est = back.model.action.target_estimator
    assert torch.equal(est.pixel_mlp[-1].weight, model.action.target_estimator.pixel_mlp[-1].weight)


def test_a_checkpoint_of_the_lever_study_loads_or_names_its_commit():
    """Configurations saved before the retirement: the kept estimator's switches become
    ``estimator``, retired levers at their neutral value go, one in use is refused by name."""
    old = {k: v for k, v in ModelConfig.tiny().to_dict().items() if k != "estimator"}
    kept = dict(
        aux_target_size=6, aux_target_mode="token", aux_target_pixels=True,
        aux_target_latents=False, aux_target_state=False, action_samples=1, estimate_shifts=0,
    )  # fmt: skip
    assert ModelConfig.from_dict({**old, **kept, "aux_target_motion": True}).estimator == "motion"
    assert ModelConfig.from_dict({**old, **kept, "aux_target_past": True}).estimator == "past"
    assert ModelConfig.from_dict({**old, "aux_target_size": 0}).estimator is None
    for retired in (
        {"aux_target_mode": "head"},
        {"aux_target_latents": True},
        {"aux_target_wrist": True},
        {"action_samples": 4},
        {"action_direct": 64},
    ):
        with pytest.raises(ValueError, match=f"retired lever .*{LEVER_COMMIT}"):
            ModelConfig.from_dict({**old, **kept, "aux_target_motion": True, **retired})
    # a selection's settings of that time: the same rule
    chosen = {"hold_start": 0.4, "action_noise_scale": 0.5, "action_samples": 1, "shift": 5.0}
    assert InferenceConfig.from_dict(chosen) == InferenceConfig(0.4, action_noise_scale=0.5)
    with pytest.raises(ValueError, match=f"inference settings: the retired lever .*{LEVER_COMMIT}"):
        InferenceConfig.from_dict({**chosen, "estimate_shifts": 3})


def test_the_token_study_feeds_the_truth_and_measures_the_estimate(est_batcher, tmp_path):
    from dwamlib.eval.diagnostics import estimate_study

    model, _ = fit_on_one_batch(est_batcher, steps=5)
    policy = est_batcher.policy(model)
    assert "target_norm" in policy.meta
    folder = policy.save(tmp_path / "p")
    out = estimate_study(
        folder, ["line_cube"], seeds=1, noises=(0.0, 0.5), max_seconds=1.0, partial=True, near=10.0
    )
    learned, exact, noisy = out["learned"], out["oracle"]["0.0"], out["oracle"]["0.5"]
    assert exact["error_std"] == pytest.approx(0.0, abs=1e-6) and exact["position_cm"] < 1e-4
    assert max(map(abs, exact["along_cm_by_time"].values())) < 1e-4
    # the partial blocks: the true position with the estimated velocity, and the reverse
    pos, vel = out["partial"]["position"], out["partial"]["velocity"]
    assert pos["position_cm"] < 1e-4 and min(pos["velocity_cm_s_by_time"].values()) > 1e-3
    assert max(vel["velocity_cm_s_by_time"].values()) < 1e-4 and vel["position_cm"] > 1e-3
    # the true velocity at the first query alone (no history yet), the estimate's afterwards
    first = out["partial"]["velocity_first"]["velocity_cm_s_by_time"]
    assert first["0.00"] < 1e-4 and first["0.80"] > 1e-3
    # the learned block's velocity error is the estimate's, not the truth's
    assert min(learned["velocity_cm_s_by_time"].values()) > 1e-3
    assert noisy["error_std"] == pytest.approx(0.5, rel=0.35)
    assert learned["error_std"] > 0.05  # five steps do not make an estimator
    assert learned["trials"] == 1 and set(learned["position_cm_by_time"]) >= {"0.00", "0.80"}
    # the truth by range: every query lies within 10 m (the truth throughout), none beyond (the
    # estimate throughout, as the learned run drives)
    within, beyond = out["near"]["within"], out["near"]["beyond"]
    assert within["position_cm"] < 1e-4 and max(within["velocity_cm_s_by_time"].values()) < 1e-4
    assert beyond["position_cm_by_time"] == pytest.approx(learned["position_cm_by_time"])
    from dwamlib.rollout import EstimateProbe
    from dwamlib.train.estimator import target_norm_of

    for bad in (dict(truth_range=(0.1, 0.05)), dict(truth_range=(0, 1), oracle=True)):
        with pytest.raises(ValueError, match="truth_range"):
            EstimateProbe(policy, target_norm_of(policy), **bad)
    plain = est_batcher.policy(DynamicWAM(replace(est_batcher.cfg, estimator=None)))
    with pytest.raises(ValueError, match="target estimator"):
        estimate_study(plain, ["line_cube"], 1)


def test_grasp_timing_with_the_truth_drives_on_the_true_target(est_batcher):
    """``grasp_timing(truth=True)``: the token reads the truth for that run alone (the arm goes
    elsewhere than on the estimate; the estimator is back afterwards); no estimator, no truth."""
    from dwamlib.eval.diagnostics import grasp_timing

    model, _ = fit_on_one_batch(est_batcher, steps=1)  # the batcher's target normaliser
    torch.manual_seed(0)
    torch.nn.init.normal_(model.action.target_in.weight, std=0.5)
    torch.nn.init.normal_(model.action.head.weight, std=0.2)
    policy = est_batcher.policy(model)
    kw = dict(seeds=1, max_seconds=1.0)
    own = grasp_timing(policy, ["line_cube"], **kw)["trials"][0]
    truth = grasp_timing(policy, ["line_cube"], truth=True, **kw)["trials"][0]
    assert abs(truth["closest_cm"] - own["closest_cm"]) > 0.1
    assert grasp_timing(policy, ["line_cube"], **kw)["trials"][0] == own
    plain = est_batcher.policy(DynamicWAM(replace(est_batcher.cfg, estimator=None)))
    with pytest.raises(ValueError, match="target estimator"):
        grasp_timing(plain, ["line_cube"], truth=True, **kw)


def test_teacher_forcing_feeds_the_token_the_truth_and_spares_the_estimator(est_batcher):
    torch.manual_seed(0)
    model = DynamicWAM(est_batcher.cfg)
    torch.nn.init.normal_(model.action.target_in.weight, std=0.5)
    torch.nn.init.normal_(model.action.head.weight, std=0.2)
    items = est_batcher.step_items(0, 4)
    x, fut, act, mask = est_batcher.inputs(items)
    target = est_batcher.target_states(items)
    noise = draw_noise(model.cfg, 4, torch.Generator().manual_seed(0))
    out = model.loss(x, fut, act, mask, noise=noise, target=target, token_target=target)
    out["action"].backward()
    est = model.action.target_estimator
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in est.parameters())
    assert model.action.target_in.weight.grad.abs().sum() > 0
    # the token reads what it is given: another target, another action loss
    moved = model.loss(x, fut, act, mask, noise=noise, target=target, token_target=target + 1.0)
    assert not torch.isclose(moved["action"], out["action"])
    # and the estimate, not the given target, is what the estimator's loss measures
    torch.testing.assert_close(moved["estimate"], out["estimate"])
    with pytest.raises(ValueError, match="no target estimator"):
        DynamicWAM(replace(est_batcher.cfg, estimator=None)).action.context(x, target)


def test_the_batches_and_the_query_give_the_estimator_the_same_input(est_batcher):
    """The static variant's estimator reads the current frame alone; the training batch and a
    query build it alike."""
    cfg = replace(est_batcher.cfg, variant="static")
    static = LatentBatcher(est_batcher.ds, est_batcher.vae, cfg)
    x, *_ = static.inputs([(0, 5)])
    ep, _ = static.ds[0]
    images = {c: ep.images[c][5] for c in cfg.views}
    enc = static.encoder()
    want = enc.frame_image(enc.views(images))
    torch.testing.assert_close(x.image, want)
    assert x.image.shape == (1, 3, *cfg.frame_size) and 0 <= x.image.min() <= x.image.max() <= 1
    hist = static.policy(DynamicWAM(cfg)).new_history()
    hist.push(images[cfg.views[0]], 0.0)
    q = enc.observation(images, ep.state[5], hist.observation(), "pick it up")
    torch.testing.assert_close(q.image, want)


def test_the_past_frame_extension_reads_the_head_frames_in_training_and_at_a_query(
    est_batcher,
):
    from dwamlib.fr3 import CONTROL_DT
    from dwamlib.model.inputs import _resize, _to_tensor

    past = LatentBatcher(
        est_batcher.ds, est_batcher.vae, replace(est_batcher.cfg, estimator="past")
    )
    k, t = past.cfg.history_count, 9
    x, *_ = past.inputs([(0, t)])
    ep, _ = past.ds[0]
    assert x.image.shape == (1, 3 * (1 + k), *past.cfg.frame_size)
    # the channels after the current frame are the head frames at the intervals' starts
    hist = past.policy(DynamicWAM(past.cfg)).new_history()
    for i in range(t + 1):
        hist.push(ep.images["head"][i], i * CONTROL_DT)
    obs = hist.observation()
    starts = obs.intervals[:, 0]
    enc = past.encoder()
    for j, s in enumerate(starts):
        got = x.image[0, 3 * (1 + j) : 3 * (2 + j)]
        if s < 0:  # before the episode's first frame: black
            assert float(got.abs().max()) == 0.0
        else:
            want = _to_tensor(_resize(ep.images["head"][s][None, None], past.cfg.frame_size))
            torch.testing.assert_close(got, want[0, 0])
    assert (starts >= 0).any() and (starts < 0).any()
    # the query builds the same input from the streaming history
    images = {c: ep.images[c][t] for c in past.cfg.views}
    q = enc.observation(images, ep.state[t], obs, "pick it up")
    torch.testing.assert_close(q.image, x.image)
    with pytest.raises(ValueError, match="past head frames"):
        enc.frame_image(enc.views(images), None)
