"""The auxiliary target head (a lever of the competent-policy study, not in the paper): a
training-only regression of the target's state relative to the grip point from the state
token."""

import numpy as np
import pytest
import torch

from dwamlib.model import DynamicWAM
from dwamlib.model.config import AUX_TARGET_FIELDS
from dwamlib.model.dynamicwam import draw_noise
from dwamlib.train.data import LatentBatcher


@pytest.fixture(scope="module")
def aux_batcher(batcher):
    cfg = batcher.cfg.__class__.from_dict({**batcher.cfg.to_dict(), "aux_target_size": 6})
    return LatentBatcher(batcher.ds, batcher.vae, cfg)


def fit_on_one_batch(batcher, steps: int = 40):
    """A fresh model's action expert trained on one batch with the auxiliary loss at weight 1:
    (the model, the auxiliary loss per step)."""
    torch.manual_seed(0)
    model = DynamicWAM(batcher.cfg)
    items = batcher.step_items(0, 8)
    x, fut, act, mask = batcher.inputs(items)
    aux = batcher.aux_targets(items)
    opt = torch.optim.AdamW(model.action.parameters(), 3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        out = model.loss(
            x, fut, act, mask, lambda_v=0.0, generator=g, aux_target=aux, lambda_aux=1.0
        )
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["aux"].detach()))
    return model, losses


def test_no_head_by_default(batcher):
    model = DynamicWAM(batcher.cfg)
    assert model.action.aux_head is None
    assert not any("aux_head" in k for k in model.state_dict())
    x, fut, act, mask = batcher.inputs([(0, 5)])
    with pytest.raises(ValueError, match="no auxiliary head"):
        model.loss(x, fut, act, mask, aux_target=torch.zeros(1, 6))


def test_targets_are_the_recorded_relative_state_standardised(aux_batcher):
    ep, _ = aux_batcher.ds[1]
    got = aux_batcher.aux_targets([(1, 7), (1, 20)])
    p = ep.privileged
    raw = np.stack([np.r_[p[t, 0:3] - p[t, 9:12], p[t, 3:6]] for t in (7, 20)])
    want = (raw - aux_batcher.aux_norm.mean) / aux_batcher.aux_norm.std
    assert got.shape == (2, len(AUX_TARGET_FIELDS))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)
    assert np.linalg.norm(raw[0, :2]) > np.linalg.norm(raw[1, :2])  # the hand closes in


def test_the_auxiliary_loss_falls_and_the_head_travels_with_the_policy(aux_batcher, tmp_path):
    model, losses = fit_on_one_batch(aux_batcher)
    assert losses[-1] < 0.3 * losses[0]
    policy = aux_batcher.policy(model)
    policy.save(tmp_path / "p")
    back = type(policy).load(tmp_path / "p")
    assert back.cfg.aux_target_size == 6
    assert torch.equal(back.model.action.aux_head.weight, model.action.aux_head.weight)


@pytest.fixture(scope="module")
def token_batcher(batcher):
    d = {**batcher.cfg.to_dict(), "aux_target_size": 6, "aux_target_mode": "token"}
    return LatentBatcher(batcher.ds, batcher.vae, batcher.cfg.__class__.from_dict(d))


def test_a_policy_that_gains_the_target_token_acts_as_before(batcher, token_batcher):
    torch.manual_seed(0)
    base = DynamicWAM(batcher.cfg).eval()
    torch.nn.init.normal_(base.action.head.weight, std=0.2)
    grown = DynamicWAM(token_batcher.cfg).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing
    assert all(k.startswith(("action.target_estimator.", "action.target_in.")) for k in missing)
    assert grown.action.aux_head is None
    x, fut, act, _ = batcher.inputs([(0, 5), (1, 9)])
    s = torch.full((2,), 0.5)
    a = base(x, fut, s, act, s)
    b = grown(x, fut, s, act, s)
    assert torch.equal(a.u_action, b.u_action) and a.aux is None
    assert b.aux.shape == (2, len(AUX_TARGET_FIELDS))
    # the estimate reads the condition latents
    x2 = type(x)(**{**x.__dict__, "cond_latents": x.cond_latents.flip(-1)})
    assert not torch.allclose(grown(x2, fut, s, act, s).aux, b.aux)


def test_the_target_estimate_learns_and_then_moves_the_actions(token_batcher):
    model, losses = fit_on_one_batch(token_batcher)
    assert losses[-1] < 0.3 * losses[0]
    assert model.action.target_in.weight.abs().sum() > 0  # the action loss taught the token


@pytest.fixture(scope="module")
def frame_batcher(token_batcher):
    d = {**token_batcher.cfg.to_dict(), "aux_target_frame": True}
    return LatentBatcher(token_batcher.ds, token_batcher.vae, token_batcher.cfg.from_dict(d))


def test_the_frame_branch_starts_silent_and_reads_the_frames_own_latent(
    token_batcher, frame_batcher
):
    torch.manual_seed(0)
    base = DynamicWAM(token_batcher.cfg).eval()
    grown = DynamicWAM(frame_batcher.cfg).eval()
    missing, unexpected = grown.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing
    assert all(k.startswith("action.target_estimator.frame_") for k in missing)
    items = [(0, 5), (1, 9)]
    x, fut, act, _ = frame_batcher.inputs(items)
    # the frame latent is the cached clip's first latent: O_t through the causal VAE alone
    enc = frame_batcher.encoder()
    ep, _ = frame_batcher.ds[0]
    one = enc.frame_latent({c: ep.images[c][5] for c in frame_batcher.cfg.views})
    torch.testing.assert_close(x.frame[:1], one, atol=1e-5, rtol=1e-5)
    s = torch.full((2,), 0.5)
    assert torch.equal(base(x, fut, s, act, s).aux, grown(x, fut, s, act, s).aux)
    # once trained, the branch depends on the frame latent
    model, losses = fit_on_one_batch(frame_batcher)
    assert losses[-1] < 0.3 * losses[0]
    assert model.action.target_estimator.frame_mlp[-1].weight.abs().sum() > 0
    model.eval()
    x2 = type(x)(**{**x.__dict__, "frame": x.frame.flip(-1)})
    assert not torch.allclose(model(x2, fut, s, act, s).aux, model(x, fut, s, act, s).aux)
    with pytest.raises(ValueError, match="frame"):
        model(type(x)(**{**x.__dict__, "frame": None}), fut, s, act, s)
    # inference encodes the frame's own latent for the estimator
    policy = frame_batcher.policy(model)
    hist = policy.new_history()
    images = {c: ep.images[c][5] for c in policy.cameras}
    hist.push(images[policy.cameras[0]], 0.0)
    obs = hist.observation()
    q = policy.encoder.observation(images, ep.state[5], obs, "pick it up")
    torch.testing.assert_close(q.frame, one)
    assert policy.query(images, ep.state[5], obs, "pick it up").shape == (policy.cfg.chunk, 8)


def test_the_frame_branch_needs_the_token():
    from dwamlib.model.config import ModelConfig

    with pytest.raises(ValueError, match="aux_target_frame"):
        ModelConfig(aux_target_frame=True)


def test_the_token_study_feeds_the_truth_and_measures_the_estimate(token_batcher, tmp_path):
    from dwamlib.eval.diagnostics import target_token_study

    model, _ = fit_on_one_batch(token_batcher, steps=5)
    policy = token_batcher.policy(model)
    assert "aux_norm" in policy.meta
    folder = policy.save(tmp_path / "p")
    out = target_token_study(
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
    from dwamlib.eval.diagnostics import EstimateProbe, target_norm_of

    for bad in (dict(truth_range=(0.1, 0.05)), dict(truth_range=(0, 1), oracle=True)):
        with pytest.raises(ValueError, match="truth_range"):
            EstimateProbe(policy, target_norm_of(policy), **bad)
    head = token_batcher.cfg.from_dict({**token_batcher.cfg.to_dict(), "aux_target_mode": "head"})
    with pytest.raises(ValueError, match="no target-estimate token"):
        target_token_study(token_batcher.policy(DynamicWAM(head)), ["line_cube"], 1)


def test_grasp_timing_with_the_truth_drives_on_the_true_target(token_batcher):
    """``grasp_timing(truth=True)``: the token reads the truth for that run alone (the arm goes
    elsewhere than on the estimate; the estimator is back afterwards); no token, no truth."""
    from dwamlib.eval.diagnostics import grasp_timing

    model, _ = fit_on_one_batch(token_batcher, steps=1)  # the batcher's target normaliser
    torch.manual_seed(0)
    torch.nn.init.normal_(model.action.target_in.weight, std=0.5)
    torch.nn.init.normal_(model.action.head.weight, std=0.2)
    policy = token_batcher.policy(model)
    kw = dict(seeds=1, max_seconds=1.0)
    own = grasp_timing(policy, ["line_cube"], **kw)["trials"][0]
    truth = grasp_timing(policy, ["line_cube"], truth=True, **kw)["trials"][0]
    assert abs(truth["closest_cm"] - own["closest_cm"]) > 0.1
    assert grasp_timing(policy, ["line_cube"], **kw)["trials"][0] == own
    head = token_batcher.cfg.from_dict({**token_batcher.cfg.to_dict(), "aux_target_mode": "head"})
    with pytest.raises(ValueError, match="target-estimate token"):
        grasp_timing(token_batcher.policy(DynamicWAM(head)), ["line_cube"], truth=True, **kw)


def test_teacher_forcing_feeds_the_token_the_truth_and_spares_the_estimator(token_batcher):
    torch.manual_seed(0)
    model = DynamicWAM(token_batcher.cfg)
    torch.nn.init.normal_(model.action.target_in.weight, std=0.5)
    torch.nn.init.normal_(model.action.head.weight, std=0.2)
    items = token_batcher.step_items(0, 4)
    x, fut, act, mask = token_batcher.inputs(items)
    aux = token_batcher.aux_targets(items)
    noise = draw_noise(model.cfg, 4, torch.Generator().manual_seed(0))
    out = model.loss(x, fut, act, mask, noise=noise, aux_target=aux, token_target=aux)
    out["action"].backward()
    est = model.action.target_estimator
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in est.parameters())
    assert model.action.target_in.weight.grad.abs().sum() > 0
    # the token reads what it is given: another target, another action loss
    moved = model.loss(x, fut, act, mask, noise=noise, aux_target=aux, token_target=aux + 1.0)
    assert not torch.isclose(moved["action"], out["action"])
    # and the estimate, not the given target, is what the auxiliary loss measures
    torch.testing.assert_close(moved["aux"], out["aux"])
    plain = token_batcher.cfg.from_dict(
        {**token_batcher.cfg.to_dict(), "aux_target_size": 0, "aux_target_mode": "head"}
    )
    with pytest.raises(ValueError, match="no target token"):
        DynamicWAM(plain).action.context(x, aux)


def test_the_batches_and_the_query_give_a_pixel_estimator_the_frame(token_batcher):
    d = {**token_batcher.cfg.to_dict(), "aux_target_pixels": True}
    pix = LatentBatcher(token_batcher.ds, token_batcher.vae, token_batcher.cfg.from_dict(d))
    x, *_ = pix.inputs([(0, 5)])
    ep, _ = pix.ds[0]
    images = {c: ep.images[c][5] for c in pix.cfg.views}
    enc = pix.encoder()
    want = enc.frame_image(enc.views(images))
    torch.testing.assert_close(x.image, want)
    assert x.image.shape == (1, 3, *pix.cfg.frame_size) and 0 <= x.image.min() <= x.image.max() <= 1
    hist = pix.policy(DynamicWAM(pix.cfg)).new_history()
    hist.push(images[pix.cfg.views[0]], 0.0)
    q = enc.observation(images, ep.state[5], hist.observation(), "pick it up")
    torch.testing.assert_close(q.image, want)
    with pytest.raises(ValueError, match="pixels"):
        model = DynamicWAM(pix.cfg)
        model.action.context(type(x)(**{**x.__dict__, "image": None}))


def test_training_windows_become_estimator_records(token_batcher):
    from dwamlib.fr3 import CONTROL_DT
    from dwamlib.train.estimator import from_batcher

    items = [(0, 5), (1, 9), (2, 3)]
    recs = from_batcher(token_batcher, items, batch=2, progress=False)
    x, *_ = token_batcher.inputs(items)
    torch.testing.assert_close(recs.cond, x.cond_latents)
    torch.testing.assert_close(recs.state, x.state)
    torch.testing.assert_close(recs.truth, token_batcher.aux_targets(items).float())
    assert recs.episode.tolist() == [0, 1, 2] and recs.frame is None and recs.image is None
    assert recs.time.tolist() == pytest.approx([5 * CONTROL_DT, 9 * CONTROL_DT, 3 * CONTROL_DT])


def test_the_pixel_estimator_reads_the_past_head_frames_in_training_and_at_a_query(
    token_batcher,
):
    from dwamlib.fr3 import CONTROL_DT
    from dwamlib.model.config import ModelConfig
    from dwamlib.model.inputs import _resize, _to_tensor

    d = {**token_batcher.cfg.to_dict(), "aux_target_pixels": True, "aux_target_past": True}
    pix = LatentBatcher(token_batcher.ds, token_batcher.vae, token_batcher.cfg.from_dict(d))
    k, t = pix.cfg.history_count, 9
    x, *_ = pix.inputs([(0, t)])
    ep, _ = pix.ds[0]
    assert x.image.shape == (1, 3 * (1 + k), *pix.cfg.frame_size)
    # the channels after the current frame are the head frames at the intervals' starts
    hist = pix.policy(DynamicWAM(pix.cfg)).new_history()
    for i in range(t + 1):
        hist.push(ep.images["head"][i], i * CONTROL_DT)
    obs = hist.observation()
    starts = obs.intervals[:, 0]
    enc = pix.encoder()
    for j, s in enumerate(starts):
        got = x.image[0, 3 * (1 + j) : 3 * (2 + j)]
        if s < 0:  # before the episode's first frame: black
            assert float(got.abs().max()) == 0.0
        else:
            want = _to_tensor(_resize(ep.images["head"][s][None, None], pix.cfg.frame_size))
            torch.testing.assert_close(got, want[0, 0])
    assert (starts >= 0).any() and (starts < 0).any()
    # the query builds the same input from the streaming history
    images = {c: ep.images[c][t] for c in pix.cfg.views}
    q = enc.observation(images, ep.state[t], obs, "pick it up")
    torch.testing.assert_close(q.image, x.image)
    with pytest.raises(ValueError, match="past head frames"):
        enc.frame_image(enc.views(images), None)
    with pytest.raises(ValueError, match="aux_target_past"):
        ModelConfig.from_dict({**token_batcher.cfg.to_dict(), "aux_target_past": True})


def test_a_blind_start_gives_the_token_the_estimated_velocity_where_the_history_is_missing(
    token_batcher,
):
    from dwamlib.train.stages import train_policy

    torch.manual_seed(0)
    model = DynamicWAM(token_batcher.cfg)
    for p in model.action.parameters():  # an estimator and a token that say something
        torch.nn.init.normal_(p, std=0.1)
    ep_len = token_batcher.ds.lengths()[0]
    items = [(0, 0), (0, ep_len - 1)]  # the first step (no history) and the last (full history)
    x, *_ = token_batcher.inputs(items)
    assert not x.interval_valid[0].any() and x.interval_valid[1].all()
    teacher = token_batcher.aux_targets(items).float()
    own = ~x.interval_valid.all(dim=-1)
    act = model.action
    ctx = act.context(x, teacher, own)
    est = ctx.target.detach()
    read = teacher.clone()
    read[0, 3:] = est[0, 3:]  # the first step: the truth's position, the estimate's velocity
    torch.testing.assert_close(ctx.head, act.context(x, read).head)
    assert not torch.allclose(ctx.head[0], act.context(x, teacher).head[0])
    torch.testing.assert_close(ctx.head[1], act.context(x, teacher).head[1])  # the truth
    # the estimate enters detached: the token's reading trains no estimator weight
    ctx.head.sum().backward()
    assert all(p.grad is None for p in act.target_estimator.parameters())
    with pytest.raises(ValueError, match="token_target"):
        act.context(x, None, own)
    with pytest.raises(ValueError, match="teacher_noise"):
        train_policy(
            token_batcher,
            "unused",
            None,
            variant="full",
            stage=3,
            model=model,
            teacher_blind_start=True,
        )
