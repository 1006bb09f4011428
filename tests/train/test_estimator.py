"""On-policy data for a policy's target estimator: the records carry the simulator's truth at
each query and the estimator's own inputs, and fitting on them lowers the estimator's error."""

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import save

from dwamlib.fr3 import CONTROL_DT, relative_target
from dwamlib.model.config import ESTIMATE_FIELDS, ModelConfig
from dwamlib.model.inputs import Normalizer
from dwamlib.policy import Policy
from dwamlib.rollout import estimator_rollouts
from dwamlib.sim import make_env
from dwamlib.train.estimator import EstimatorRecords, fit
from dwamlib.utils.augment import random_shift


@pytest.fixture(scope="module")
def estimator_policy():
    cfg = ModelConfig.tiny(variant="full", estimator="motion")
    policy = Policy.untrained(cfg, seed=0)
    norm = Normalizer(np.zeros(6), np.array([0.1, 0.1, 0.05, 0.05, 0.05, 0.05]))
    policy.meta["target_norm"] = norm.to_dict()
    return policy, norm


@pytest.fixture(scope="module")
def records(estimator_policy):
    policy, _ = estimator_policy
    return estimator_rollouts(
        policy, ["line_cube"], [20000, 20001], max_seconds=1.0, progress=False
    )


def test_records_carry_the_truth_and_the_estimators_inputs_of_each_query(estimator_policy, records):
    policy, norm = estimator_policy
    recs, info = records
    per_episode = int(np.ceil(1.0 / (policy.cfg.chunk * CONTROL_DT)))
    assert info["trials"] == 2 and len(recs) == 2 * per_episode
    assert recs.episode.tolist() == [0] * per_episode + [1] * per_episode
    assert recs.time[0] == 0.0 and recs.time[1] == pytest.approx(policy.cfg.chunk * CONTROL_DT)
    assert recs.truth.shape == (len(recs), len(ESTIMATE_FIELDS))
    env = make_env("line_cube", seed=20001, cameras=())
    env.reset(20001)
    want = norm.normalise(relative_target(env.privileged_state())[None])[0]
    env.close()
    np.testing.assert_allclose(recs.truth[per_episode].numpy(), want, rtol=1e-5, atol=1e-5)
    # the full variant's estimator reads the frame, the K renderings and the descriptors
    k = policy.cfg.history_count
    assert recs.image.shape[1:] == (3 * (1 + k), *policy.cfg.frame_size)
    assert recs.image.dtype == torch.uint8
    assert recs.kinematics.shape == (len(recs), policy.cfg.estimator_kinematics)


def test_fitting_on_the_records_lowers_the_estimators_error(estimator_policy, records, tmp_path):
    policy, _ = estimator_policy
    recs, _ = records
    many = EstimatorRecords.cat([recs] * 4)  # four "collections": the episodes stay distinct
    assert many.episode.unique().numel() == 8
    before = {k: v.clone() for k, v in policy.model.action.target_estimator.state_dict().items()}
    report = fit(policy, many, steps=150, lr=3e-3, held_out=0.25, progress=False)
    assert report["train_mse"][1] < 0.3 * report["train_mse"][0]
    after = policy.model.action.target_estimator.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    path = many.save(tmp_path / "recs.safetensors")
    back = EstimatorRecords.load(path)
    assert torch.equal(back.image, many.image) and torch.equal(back.episode, many.episode)
    # records of another estimator's inputs are refused by name
    static = ModelConfig.tiny(variant="static", estimator="motion")
    with pytest.raises(ValueError, match="channels"):
        replace(recs, kinematics=None).for_estimator(static)
    with pytest.raises(ValueError, match="kinematic"):
        replace(recs, kinematics=None).for_estimator(policy.cfg)
    with pytest.raises(ValueError, match="carry the kinematics"):
        EstimatorRecords.join([replace(recs, kinematics=None), recs])
    (tmp_path / "bad.safetensors").write_bytes(save({"x": torch.zeros(1)}))
    with pytest.raises(ValueError, match="estimator records"):
        EstimatorRecords.load(tmp_path / "bad.safetensors")


def test_a_flung_targets_record_is_left_out_of_the_fit(estimator_policy, records):
    """A record whose truth lies beyond GLITCH_STD (a target flung by a contact) changes
    nothing: the fit with it added to an episode equals the fit without it, bit for bit, and
    reports it."""
    policy, _ = estimator_policy
    recs, _ = records
    flung = recs[:1]
    flung = replace(flung, truth=flung.truth.clone())
    flung.truth[0, 4] = 265.0  # the flow_only recipe's rollout: 7 m/s across the table
    est = policy.model.action.target_estimator
    start = copy.deepcopy(est.state_dict())
    clean = fit(policy, recs, steps=5, held_out=0.5, progress=False)
    weights = copy.deepcopy(est.state_dict())
    est.load_state_dict(start)
    both = fit(policy, EstimatorRecords.join([recs, flung]), steps=5, held_out=0.5, progress=False)
    assert both["glitches"] == 1 and clean["glitches"] == 0
    assert both["losses"] == clean["losses"]
    assert all(torch.equal(weights[k], v) for k, v in est.state_dict().items())
    est.load_state_dict(start)
    with pytest.raises(ValueError, match="GLITCH_STD"):
        fit(policy, flung, steps=1, held_out=0.0, progress=False)


def test_records_of_an_older_estimator_load_with_the_inputs_it_read(records, tmp_path):
    """A records file saved before the estimator's inputs narrowed (it also held condition
    latents and states) loads with what the estimator reads today."""
    recs, _ = records
    old = {
        "cond": torch.zeros(len(recs), 0, 2, 8, 8),
        "state": torch.zeros(len(recs), 8),
        **{k: getattr(recs, k).contiguous() for k in EstimatorRecords.FIELDS},
    }
    (tmp_path / "old.safetensors").write_bytes(save(old))
    back = EstimatorRecords.load(tmp_path / "old.safetensors")
    assert torch.equal(back.image, recs.image) and torch.equal(back.truth, recs.truth)


def test_rollouts_in_randomised_scenes_see_the_scene_and_keep_the_truth(estimator_policy):
    """estimator_rollouts(visual_shift="randomised"): the records' frames are the randomised
    scene's, the truth is the clean scene's (colours and lights change no physics)."""
    policy, _ = estimator_policy
    clean, _ = estimator_rollouts(policy, ["line_cube"], [20003], max_seconds=0.1, progress=False)
    rnd, _ = estimator_rollouts(
        policy, ["line_cube"], [20003], max_seconds=0.1, visual_shift="randomised", progress=False
    )
    torch.testing.assert_close(rnd.truth, clean.truth)
    env = make_env("line_cube", seed=20003, cameras=policy.cameras, visual_shift="randomised")
    env.reset(20003)
    frame = np.asarray(env.render("head"))[None]
    env.close()
    k = policy.cfg.history_count  # the current frame's three channels come first
    want = policy.encoder.frame_image(frame, flow_rgb=np.zeros((1, k, 8, 8, 3), np.uint8))[:, :3]
    torch.testing.assert_close(rnd.pixels()[:1, :3], want, atol=1 / 255, rtol=0)
    assert (rnd.pixels()[:1, :3] - clean.pixels()[:1, :3]).abs().amax(1).gt(
        0.1
    ).float().mean() > 0.3


def test_the_demonstrations_records_are_the_training_batches_without_the_vae(
    estimator_policy, demo_root
):
    """``from_batcher``: every demonstrated state (``WindowSampler.every_step``) without
    encoding a latent, the same frames and truth as the training batches give, and records that
    join a rollout's."""
    from dwamlib.dataset import DemoDataset
    from dwamlib.train.data import LatentBatcher
    from dwamlib.train.estimator import from_batcher

    policy, _ = estimator_policy
    b = LatentBatcher.for_policy(
        DemoDataset(demo_root, "train"), policy, windows_per_episode=1, resample_windows=False
    )
    items = b.stream.sampler.every_step(2)
    lengths = b.stream.sampler.lengths
    assert items == [(e, t) for e, n in enumerate(lengths) for t in range(0, n, 2)]
    with pytest.raises(ValueError, match="stride"):
        b.stream.sampler.every_step(0)
    recs = from_batcher(b, items, progress=False)
    assert len(recs) == len(items) and len(b.latents) == 0  # no VAE ran
    with pytest.raises(ValueError, match="empty"):
        from_batcher(b, [], progress=False)
    x, *_ = b.inputs(items[:3])  # the training batches' path, through the VAE
    torch.testing.assert_close(recs.pixels()[:3], x.image, atol=1 / 255, rtol=0)
    torch.testing.assert_close(recs.truth, b.target_states(items).float())
    from dwamlib.model.dynamicwam import kinematic_input

    kin = kinematic_input(x.features, x.interval_valid, x.acceleration_valid)
    torch.testing.assert_close(recs.kinematics[:3], kin)
    rollout, _ = estimator_rollouts(policy, ["line_cube"], [20004], max_seconds=0.1, progress=False)
    pool = EstimatorRecords.cat([rollout, recs])
    assert len(pool) == len(rollout) + len(recs)
    report = fit(policy, pool, steps=2, held_out=0.25, progress=False)
    assert np.isfinite(report["held_out_mse"]).all()


def test_record_errors_are_the_estimates_distance_in_physical_units(estimator_policy, records):
    """``record_errors``: truth set off the estimate by a known standardised step reads back
    as that step times the normaliser's std, in cm and cm/s."""
    from dwamlib.train.estimator import record_errors

    policy, _ = estimator_policy  # std 0.1, 0.1, 0.05 m and 0.05 m/s on each velocity axis
    recs, _ = records
    est = policy.model.action.target_estimator.eval()
    with torch.no_grad():
        e = est(recs.pixels(), recs.kinematics)
    step = torch.tensor([0.3, 0.4, 0.0, 0.0, 0.0, 1.0])
    got = record_errors(policy, replace(recs, truth=e - step))
    assert got["records"] == len(recs)
    assert got["position_cm"] == pytest.approx(5.0, rel=1e-5)  # 100 * |(0.03, 0.04, 0)|
    assert got["velocity_cm_s"] == pytest.approx(5.0, rel=1e-5)
    np.testing.assert_allclose(got["velocity_rms_cm_s"], [0.0, 0.0, 5.0], atol=1e-5)
    with pytest.raises(ValueError, match="no records"):
        record_errors(policy, recs[torch.zeros(0, dtype=torch.long)])


def test_the_estimator_starts_silent_and_once_fitted_reads_the_pixels(estimator_policy, records):
    """A new estimator's estimate is zero (a policy that gains one acts as before); once fitted
    it depends on the frames; the fit's shifts move the uint8 frames by the draws given."""
    policy, _ = estimator_policy
    recs, _ = records
    fresh = Policy.untrained(policy.cfg, seed=1).model.action.target_estimator
    assert torch.equal(fresh(recs.pixels(), recs.kinematics), torch.zeros(len(recs), 6))
    fresh.train()
    fit_policy = Policy.untrained(policy.cfg, seed=1)
    fit_policy.meta["target_norm"] = policy.meta["target_norm"]
    fit(fit_policy, EstimatorRecords.cat([recs] * 4), steps=30, held_out=0.25, progress=False)
    est = fit_policy.model.action.target_estimator
    a = est(recs.pixels(), recs.kinematics)
    assert not torch.allclose(a, est(recs.pixels().flip(-1), recs.kinematics))
    img = recs.pixels()
    assert random_shift(img, 4, torch.Generator().manual_seed(0)).shape == img.shape
    shifted = recs.pixels(4, torch.Generator().manual_seed(0))
    assert torch.equal(shifted, random_shift(img, 4, torch.Generator().manual_seed(0)))
