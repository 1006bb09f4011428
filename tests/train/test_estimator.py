"""On-policy data for a token policy's target estimator: the records carry the simulator's
truth at each query, and fitting on them lowers the estimator's error."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import save

from dwamlib.fr3 import CONTROL_DT, relative_target
from dwamlib.model.config import AUX_TARGET_FIELDS, ModelConfig
from dwamlib.model.inputs import Normalizer
from dwamlib.policy import Policy
from dwamlib.sim import make_env
from dwamlib.train.estimator import (
    EstimatorRecords,
    collect,
    collect_ticks,
    fit,
    grow,
    random_shift,
    restart_pixel_branch,
    transplant_estimator,
)


@pytest.fixture(scope="module")
def token_policy():
    cfg = replace(ModelConfig.tiny(variant="full"), aux_target_size=6, aux_target_mode="token")
    policy = Policy.untrained(cfg, seed=0)
    norm = Normalizer(np.zeros(6), np.array([0.1, 0.1, 0.05, 0.05, 0.05, 0.05]))
    policy.meta["aux_norm"] = norm.to_dict()
    return policy, norm


@pytest.fixture(scope="module")
def records(token_policy):
    policy, _ = token_policy
    return collect(policy, ["line_cube"], [20000, 20001], max_seconds=1.0, progress=False)


def pixels_alone(policy) -> Policy:
    """``policy`` with an estimator of the pixels alone (current and past head frames, no
    latents, no state), the kind the records without the VAE are for."""
    return grow(
        policy,
        aux_target_pixels=True,
        aux_target_past=True,
        aux_target_state=False,
        aux_target_latents=False,
    )


def estimator_args(policy, out, data, cache, **changes):
    """``lever.py estimator``'s arguments: the given policy folder, output, data and latent
    cache, one fit step and no rounds, every lever off unless ``changes`` sets it."""
    import argparse

    args = dict(
        policy=str(policy), out=str(out), rounds=0, seeds=1, steps=1, lr=1e-3, threads=1,
        data=None if data is None else str(data), windows=1, cache_dir=str(cache), pixels=False,
        past=False, shift=4, visual_shift=None, hold_start=None, records=[], first_seed=None,
        no_state=False, only_pixels=False, every_step=None, every_tick=None, approach_only=False,
        image_size=None, restart_pixels=False, prefit=False, jitter=0.0, wrist=False, fit_only=None,
        first_queries=0, demo_first_queries=False,
    )  # fmt: skip
    return argparse.Namespace(**{**args, **changes})


def test_records_carry_the_truth_of_each_query(token_policy, records):
    policy, norm = token_policy
    recs, info = records
    per_episode = int(np.ceil(1.0 / (policy.cfg.chunk * CONTROL_DT)))
    assert info["trials"] == 2 and len(recs) == 2 * per_episode
    assert recs.episode.tolist() == [0] * per_episode + [1] * per_episode
    assert recs.time[0] == 0.0 and recs.time[1] == pytest.approx(policy.cfg.chunk * CONTROL_DT)
    assert recs.truth.shape == (len(recs), len(AUX_TARGET_FIELDS)) and recs.frame is None
    env = make_env("line_cube", seed=20001, cameras=())
    env.reset(20001)
    want = norm.normalise(relative_target(env.privileged_state())[None])[0]
    env.close()
    np.testing.assert_allclose(recs.truth[per_episode].numpy(), want, rtol=1e-5, atol=1e-5)
    # the estimator's inputs are the policy's own condition latents and normalised state
    assert recs.cond.shape[1:] == (policy.cfg.latent_channels, *recs.cond.shape[2:])
    assert torch.isfinite(recs.cond).all() and recs.state.shape == (len(recs), 8)


def test_fitting_on_the_records_lowers_the_estimators_error(token_policy, records, tmp_path):
    policy, _ = token_policy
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
    assert torch.equal(back.cond, many.cond) and torch.equal(back.episode, many.episode)
    # records with inputs an estimator does not read join its own once stripped of them
    rich = replace(recs, image=torch.zeros(len(recs), 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(ValueError, match="carry the image"):
        EstimatorRecords.join([rich, recs])
    joined = EstimatorRecords.join([rich.for_estimator(policy.cfg), recs])
    assert joined.image is None and len(joined) == 2 * len(recs)
    (tmp_path / "bad.safetensors").write_bytes(save({"x": torch.zeros(1)}))
    with pytest.raises(ValueError, match="estimator records"):
        EstimatorRecords.load(tmp_path / "bad.safetensors")


def test_a_grown_pixel_branch_starts_silent_and_records_keep_the_frames(token_policy, tmp_path):
    policy, norm = token_policy
    grown = grow(policy, aux_target_pixels=True)
    assert grown.cfg.aux_target_pixels and grown.model.action.target_estimator.pixel_net is not None
    recs, _ = collect(grown, ["line_cube"], [20002], max_seconds=0.5, progress=False)
    assert recs.image.dtype == torch.uint8 and recs.image.shape[1:] == (3, *grown.cfg.frame_size)
    env = make_env("line_cube", seed=20002, cameras=grown.cameras)
    env.reset(20002)
    want = grown.encoder.frame_image(np.asarray(env.render("head"))[None])
    env.close()
    torch.testing.assert_close(recs.pixels()[:1], want, atol=1 / 255, rtol=0)
    est_old = policy.model.action.target_estimator
    est_new = grown.model.action.target_estimator
    torch.testing.assert_close(
        est_new(recs.cond, None, recs.state, recs.pixels()), est_old(recs.cond, None, recs.state)
    )
    # once fitted the estimate depends on the pixels; shifts keep the frame's size
    fit(grown, EstimatorRecords.cat([recs] * 4), steps=30, held_out=0.25, progress=False)
    a = est_new(recs.cond, None, recs.state, recs.pixels())
    b = est_new(recs.cond, None, recs.state, recs.pixels().flip(-1))
    assert not torch.allclose(a, b)
    img = recs.pixels()
    assert random_shift(img, 4, torch.Generator().manual_seed(0)).shape == img.shape
    # the fit's shifted frames: the uint8 frames shifted, then made float, by the same draws
    shifted = recs.pixels(4, torch.Generator().manual_seed(0))
    assert torch.equal(shifted, random_shift(img, 4, torch.Generator().manual_seed(0)))
    # the fit's colour jitter reaches the branch: the same seed without it fits other weights
    plain, again, jittered = (grow(policy, aux_target_pixels=True) for _ in range(3))
    many = EstimatorRecords.cat([recs] * 4)
    for p, jitter in ((plain, 0.0), (again, 0.0), (jittered, 0.4)):
        fit(p, many, steps=5, held_out=0.25, jitter=jitter, progress=False)
    a, a2, b = (
        p.model.action.target_estimator.pixel_mlp[0].weight for p in (plain, again, jittered)
    )
    assert torch.equal(a, a2) and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="not estimator branches"):
        grow(policy, chunk=8)


def test_branches_without_the_state_ignore_it(token_policy):
    policy, _ = token_policy
    grown = grow(policy, aux_target_pixels=True, aux_target_past=True, aux_target_state=False)
    cfg = grown.cfg
    assert cfg.aux_target_past and not cfg.aux_target_state
    est = grown.model.action.target_estimator
    k = cfg.history_count
    torch.manual_seed(0)
    cond = torch.randn(2, cfg.latent_channels, cfg.condition_latent_frames, *cfg.latent_grid)
    image = torch.rand(2, 3 * (1 + k), *cfg.frame_size)
    state = torch.randn(2, cfg.state_size)
    # silent at first: the condition latents' branch alone, as the policy estimated before
    torch.testing.assert_close(
        est(cond, None, state, image), policy.model.action.target_estimator(cond, None, state)
    )
    for p in est.pixel_mlp[-1].parameters():  # a trained head: the pixels now count
        torch.nn.init.normal_(p)
    a = est(cond, None, state, image)
    torch.testing.assert_close(a, est(cond, None, -state, image))
    assert not torch.allclose(a, est(cond, None, state, image.flip(-1)))
    with pytest.raises(ValueError, match="given it back"):
        grow(grown, aux_target_state=True)


def test_an_estimator_of_the_pixels_alone_reads_nothing_else(token_policy):
    policy, _ = token_policy
    fields = dict(aux_target_pixels=True, aux_target_past=True, aux_target_state=False)
    alone = grow(policy, **fields, aux_target_latents=False)
    est = alone.model.action.target_estimator
    assert est.net is None and est.frame_net is None and est.pixel_net is not None
    cfg = alone.cfg
    torch.manual_seed(1)
    cond = torch.randn(2, cfg.latent_channels, cfg.condition_latent_frames, *cfg.latent_grid)
    image = torch.rand(2, 3 * (1 + cfg.history_count), *cfg.frame_size)
    state = torch.randn(2, cfg.state_size)
    assert float(est(cond, None, state, image).detach().abs().max()) == 0.0  # silent at first
    for p in est.pixel_mlp[-1].parameters():
        torch.nn.init.normal_(p)
    a = est(cond, None, state, image)
    torch.testing.assert_close(a, est(torch.randn_like(cond), None, -state, image))
    assert not torch.allclose(a, est(cond, None, state, image.flip(-1)))
    with pytest.raises(ValueError, match="given it back"):
        grow(alone, aux_target_latents=True)
    with pytest.raises(ValueError, match="needs a branch"):
        grow(policy, aux_target_latents=False)


def test_rollouts_in_randomised_scenes_see_the_scene_and_keep_the_truth(token_policy):
    """collect(visual_shift="randomised"): the records' frames are the randomised scene's, the
    truth is the clean scene's (colours and lights change no physics)."""
    policy, _ = token_policy
    grown = grow(policy, aux_target_pixels=True)
    clean, _ = collect(grown, ["line_cube"], [20003], max_seconds=0.1, progress=False)
    rnd, _ = collect(
        grown, ["line_cube"], [20003], max_seconds=0.1, visual_shift="randomised", progress=False
    )
    torch.testing.assert_close(rnd.truth, clean.truth)
    env = make_env("line_cube", seed=20003, cameras=grown.cameras, visual_shift="randomised")
    env.reset(20003)
    want = grown.encoder.frame_image(np.asarray(env.render("head"))[None])
    env.close()
    torch.testing.assert_close(rnd.pixels()[:1], want, atol=1 / 255, rtol=0)
    assert (rnd.pixels()[:1] - clean.pixels()[:1]).abs().amax(1).gt(0.1).float().mean() > 0.3


def test_the_lever_scripts_estimator_caches_the_training_windows_latents(
    token_policy, demo_root, tmp_path
):
    """``lever.py estimator --data --cache-dir``: the training windows' latents, encoded for the
    records beside the rollouts, are written to the cache, so the next fit on them reads them."""
    from dwamlib.dataset import DemoDataset
    from dwamlib.train.data import LatentBatcher
    from tests.scripts import lever_script

    lever = lever_script()
    policy, _ = token_policy
    src = policy.save(tmp_path / "policy")
    cache = tmp_path / "cache"
    lever.estimator(estimator_args(src, tmp_path / "out", demo_root, cache))
    again = LatentBatcher.for_policy(
        DemoDataset(demo_root, "train"), Policy.load(src), windows_per_episode=1,
        resample_windows=False, cache_dir=cache,
    )  # fmt: skip
    assert list(cache.iterdir()) == [again.cache_path] and len(again.latents) > 0
    before = len(again.latents)
    items = again.stream.global_items(0, again.stream.per_epoch)
    again.inputs(items)  # every window's latents come from the cache: nothing new is encoded
    assert len(again.latents) == before


def test_an_estimator_of_the_pixels_alone_reads_every_demonstrated_state_without_the_vae(
    token_policy, demo_root
):
    """``from_batcher`` for an estimator of the pixels alone: every demonstrated state
    (``WindowSampler.every_step``) without encoding a latent, the same frames, states and truth as
    the training batches give, and records that join a rollout's."""
    from dwamlib.dataset import DemoDataset
    from dwamlib.train.data import LatentBatcher
    from dwamlib.train.estimator import from_batcher

    policy, _ = token_policy
    alone = pixels_alone(policy)
    b = LatentBatcher.for_policy(
        DemoDataset(demo_root, "train"), alone, windows_per_episode=1, resample_windows=False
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
    assert recs.cond.shape[1] == 0 and recs.image.dtype == torch.uint8
    x, *_ = b.inputs(items[:3])  # the training batches' path, through the VAE
    torch.testing.assert_close(recs.pixels()[:3], x.image, atol=1 / 255, rtol=0)
    torch.testing.assert_close(recs.state[:3], x.state)
    torch.testing.assert_close(recs.truth, b.aux_targets(items).float())
    rollout, _ = collect(alone, ["line_cube"], [20004], max_seconds=0.1, progress=False)
    assert rollout.cond.shape[1] > 0  # a rollout keeps the latents it computed
    pool = EstimatorRecords.cat([rollout.for_estimator(alone.cfg), recs])
    assert pool.cond.shape[1] == 0 and len(pool) == len(rollout) + len(recs)
    report = fit(alone, pool, steps=2, held_out=0.25, progress=False)
    assert np.isfinite(report["held_out_mse"]).all()


def test_records_at_every_tick_hold_the_queries_records_and_the_ticks_between(token_policy):
    """``collect_ticks``: the policy drives as in ``collect``; at the query ticks the records
    are the queries' own (frames, state, truth), and between them they follow the stride."""
    from dwamlib.train.estimator import collect_ticks

    policy, _ = token_policy
    alone = pixels_alone(policy).with_hold_start(0.2)
    hold, chunk = 4, alone.cfg.chunk  # 0.2 s at 20 Hz
    at_queries, info = collect(alone, ["line_cube"], [20005], max_seconds=2.0, progress=False)
    ticks, tinfo = collect_ticks(alone, ["line_cube"], [20005], stride=2, max_seconds=2.0)
    assert tinfo["successes"] == info["successes"] and tinfo["trials"] == 1
    assert "new_history" not in vars(alone)  # the policy's own history again
    want_t = (hold + np.arange(0, 40 - hold, 2)) * CONTROL_DT
    np.testing.assert_allclose(ticks.time.numpy(), want_t, atol=1e-6)
    query = np.isclose(
        ticks.time.numpy()[:, None], at_queries.time.numpy()[None], atol=1e-6
    ).argmax(0)
    assert len(at_queries) == len(range(hold, 40, chunk))
    torch.testing.assert_close(ticks.image[query], at_queries.image)
    torch.testing.assert_close(ticks.state[query], at_queries.state)
    torch.testing.assert_close(ticks.truth[query], at_queries.truth)
    assert not torch.equal(ticks.image[query[0] + 1], ticks.image[query[0]])  # a tick between
    with pytest.raises(ValueError, match="pixels alone"):
        collect_ticks(policy, ["line_cube"], [20005], progress=False)


def test_first_queries_are_the_rollouts_first_records_and_the_demonstrations_hold_end(
    token_policy, tmp_path
):
    """``first_queries``: one record per rollout, its first query's as ``collect`` keeps it from
    a whole rollout; and a demonstration that held as long shows the same state at the step its
    hold ends (``first_query_items``), frames, state and truth alike."""
    from dwamlib.dataset import CollectConfig, DemoDataset
    from dwamlib.dataset import collect as collect_demos
    from dwamlib.train.data import LatentBatcher
    from dwamlib.train.estimator import first_queries, first_query_items, from_batcher

    policy, _ = token_policy
    alone = pixels_alone(policy).with_hold_start(0.2)
    firsts = first_queries(alone, ["line_cube"], [3, 4], progress=False)
    whole, _ = collect(alone, ["line_cube"], [3, 4], max_seconds=1.0, progress=False)
    first = [int(np.flatnonzero(whole.episode.numpy() == e)[0]) for e in (0, 1)]
    assert len(firsts) == 2 and firsts.episode.tolist() == [0, 1]
    np.testing.assert_allclose(firsts.time.numpy(), 0.2, atol=1e-6)
    torch.testing.assert_close(firsts.image, whole.image[first])
    torch.testing.assert_close(firsts.truth, whole.truth[first])
    root = tmp_path / "held"
    cfg = CollectConfig(image_size=(64, 64), hold_start=0.2)
    collect_demos(["line_cube"], 5, root, cfg=cfg, workers=1, progress=False)
    ds = DemoDataset(root, "all")
    items = first_query_items(ds, alone.hold_start)
    assert items == [(e, 4) for e in range(len(ds))]  # 0.2 s at 20 Hz
    with pytest.raises(ValueError, match="hold their start pose 0.2 s, the policy 0.4 s"):
        first_query_items(ds, 0.4)
    b = LatentBatcher.for_policy(ds, alone, windows_per_episode=1, resample_windows=False)
    demos = from_batcher(b, items, progress=False)
    seeds = [ds[e][0].seed for e in range(len(ds))]
    mine = first_queries(alone, ["line_cube"], seeds, progress=False).for_estimator(alone.cfg)
    torch.testing.assert_close(demos.image, mine.image)
    torch.testing.assert_close(demos.state, mine.state)
    torch.testing.assert_close(demos.truth, mine.truth)


def test_the_lever_scripts_estimator_fits_on_first_queries_of_new_seeds_and_of_the_demos(
    token_policy, demo_root, tmp_path
):
    """``lever.py estimator --first-queries N --demo-first-queries``: N new seeds per task from
    30000 whose first query alone is kept (and read again on a resumed run), and every training
    demonstration's, join the fit."""
    from dwamlib.sim import TASKS
    from tests.scripts import lever_script

    lever = lever_script()
    policy, _ = token_policy
    src = pixels_alone(policy).save(tmp_path / "policy")  # no hold, as demo_root's demos
    out = tmp_path / "out"
    args = estimator_args(
        src, out, demo_root, tmp_path / "cache", prefit=True, first_queries=1,
        demo_first_queries=True,
    )  # fmt: skip
    lever.estimator(args)
    firsts = EstimatorRecords.load(out / "first_queries.safetensors")
    assert len(firsts) == len(TASKS)
    np.testing.assert_allclose(firsts.time.numpy(), 0.0, atol=1e-6)
    assert (out / "prefit" / "policy").exists()
    stamp = (out / "first_queries.safetensors").stat().st_mtime_ns
    lever.estimator(args)  # resumed: the first queries are read, not collected again
    assert (out / "first_queries.safetensors").stat().st_mtime_ns == stamp
    with pytest.raises(SystemExit, match="add --data"):
        lever.estimator(estimator_args(src, out, None, tmp_path / "cache", demo_first_queries=True))
    held = pixels_alone(policy).with_hold_start(0.2).save(tmp_path / "held")
    with pytest.raises(SystemExit, match="hold their start pose 0 s, the policy 0.2 s"):
        lever.estimator(
            estimator_args(held, out, demo_root, tmp_path / "cache", demo_first_queries=True)
        )


def test_record_errors_are_the_estimates_distance_in_physical_units(token_policy, records):
    """``record_errors``: truth set off the estimate by a known standardised step reads back
    as that step times the normaliser's std, in cm and cm/s."""
    from dwamlib.train.estimator import record_errors

    policy, _ = token_policy  # std 0.1, 0.1, 0.05 m and 0.05 m/s on each velocity axis
    recs, _ = records
    est = policy.model.action.target_estimator.eval()
    with torch.no_grad():
        e = est(recs.cond, recs.frame, recs.state, recs.pixels())
    step = torch.tensor([0.3, 0.4, 0.0, 0.0, 0.0, 1.0])
    got = record_errors(policy, replace(recs, truth=e - step))
    assert got["records"] == len(recs)
    assert got["position_cm"] == pytest.approx(5.0, rel=1e-5)  # 100 * |(0.03, 0.04, 0)|
    assert got["velocity_cm_s"] == pytest.approx(5.0, rel=1e-5)
    np.testing.assert_allclose(got["velocity_rms_cm_s"], [0.0, 0.0, 5.0], atol=1e-5)
    with pytest.raises(ValueError, match="no records"):
        record_errors(policy, recs[torch.zeros(0, dtype=torch.long)])


def test_the_lever_scripts_first_look_scores_the_first_query_after_each_look(
    token_policy, tmp_path
):
    """``lever.py first-look``: per look, the estimator fitted on new seeds' first queries and
    scored on others, before and after; the records kept per look; overlapping seeds refused."""
    import json

    from dwamlib.sim import TASKS
    from tests.scripts import lever_script

    lever = lever_script()
    policy, _ = token_policy
    src = pixels_alone(policy).save(tmp_path / "policy")
    args = lever.parser().parse_args(
        ["first-look", "--policy", str(src), "--holds", "0,0.2", "--seeds", "1",
         "--test-seeds", "1", "--test-first", "31000", "--steps", "1", "--threads", "1",
         "--records-dir", str(tmp_path / "recs"), "--out", str(tmp_path / "look.json")]
    )  # fmt: skip
    lever.first_look(args)
    got = json.loads((tmp_path / "look.json").read_text())
    assert sorted(got) == ["0", "0.2"]
    for look in got.values():
        assert look["fit_records"] == len(TASKS) and look["after"]["records"] == len(TASKS)
        assert np.isfinite(look["after"]["velocity_cm_s"]) and look["steps"] == 1
    firsts = EstimatorRecords.load(tmp_path / "recs" / "train_h0.2.safetensors")
    np.testing.assert_allclose(firsts.time.numpy(), 0.2, atol=1e-6)
    assert sorted(p.name for p in (tmp_path / "recs").iterdir()) == [
        "test_h0.2.safetensors", "test_h0.safetensors", "train_h0.2.safetensors",
        "train_h0.safetensors",
    ]  # fmt: skip
    args.test_first = 30000
    with pytest.raises(SystemExit, match="overlaps"):
        lever.first_look(args)


def test_the_approach_records_stop_at_each_episodes_first_close():
    """``before_first_close``: per episode (in time order, whatever the records' order), the
    records before the gripper's opening first falls to the threshold, none after it, even where
    the gripper opens again (a retry: episode 0's last record)."""
    norm = Normalizer(np.full(8, 0.5), np.full(8, 2.0))  # the state as the records hold it
    opening = [1.0, 1.0, 0.9, 1.0, 1.0, 1.0, 1.0, 0.3]  # episode 0: shut at its third record
    episode = [0, 0, 0, 0, 1, 1, 1, 1]  # episode 1: shut at its last record
    time = [0.4, 0.5, 0.6, 0.7, 0.4, 0.5, 0.6, 0.7]
    order = [3, 0, 6, 2, 1, 5, 7, 4]  # shuffled: time, not position, orders an episode
    raw = np.zeros((8, 8))
    raw[:, -1] = opening
    recs = EstimatorRecords(
        torch.zeros(8, 0, 2, 8, 8),
        None,
        torch.from_numpy(norm.normalise(raw)).float(),
        torch.arange(8, dtype=torch.float32)[:, None].repeat(1, 6),
        torch.tensor(time),
        torch.tensor(episode),
    )[torch.tensor(order)]
    kept = recs.before_first_close(norm)
    assert sorted(kept.truth[:, 0].int().tolist()) == [0, 1, 4, 5, 6]


def test_shift_averaged_estimates_are_the_mean_over_the_shifted_copies(token_policy, tmp_path):
    """``estimate_shifts=n`` (a sampler setting): at inference the pixel branch's estimate is the
    mean of its one-pass estimates of the 3 x 3 copies shifted by -n, 0, n pixels; training reads
    one copy; a saved policy keeps it; an estimator without pixels refuses it."""
    from dwamlib.model.dynamicwam import shifted_copies

    policy, _ = token_policy
    alone = pixels_alone(policy)
    est = alone.model.action.target_estimator
    for p in est.pixel_mlp[-1].parameters():
        torch.nn.init.normal_(p, std=0.1)
    cfg = alone.cfg
    torch.manual_seed(2)
    image = torch.rand(2, 3 * (1 + cfg.history_count), *cfg.frame_size)
    cond = torch.zeros(2, 0, cfg.condition_latent_frames, *cfg.latent_grid)
    state = torch.randn(2, 8)
    copies = shifted_copies(image, 3)
    torch.testing.assert_close(copies[4 * 2 : 5 * 2], image)  # the unshifted copy is k = 4
    torch.testing.assert_close(copies[0, :, 3:, 3:], image[0, :, :-3, :-3])  # (-3, -3): moved
    one = [est(cond, None, state, copies[2 * k : 2 * k + 2]) for k in range(9)]
    plain = est(cond, None, state, image)
    alone.with_sampler(estimate_shifts=3)
    with torch.no_grad():
        torch.testing.assert_close(est(cond, None, state, image), torch.stack(one).mean(0))
        assert not torch.allclose(est(cond, None, state, image), plain)
    est.train()
    torch.testing.assert_close(est(cond, None, state, image), plain)  # training: one copy
    est.eval()
    again = Policy.load(alone.save(tmp_path / "shifted"))
    assert again.cfg.estimate_shifts == 3
    with pytest.raises(ValueError, match="estimate_shifts"):
        policy.with_sampler(estimate_shifts=2)  # no pixel branch


def test_pixel_branch_folds_a_finer_frame_onto_the_same_grid():
    """A 64 px frame and a 96 x 64 composite keep their layers (and so every saved estimator
    its weights' names); a 128 px frame is folded losslessly into 2 x 2 cells of pixels along
    channels first, so the same convolutions run on the same 8 x 8 grid and its head is no
    wider; the fold keeps every pixel (a pixel's change reaches the estimate)."""
    from dwamlib.model.config import pixel_fold
    from dwamlib.model.dynamicwam import TargetEstimator

    assert [pixel_fold(s) for s in [(64, 64), (96, 64), (127, 127)]] == [1, 1, 1]
    assert [pixel_fold(s) for s in [(128, 128), (255, 96), (256, 256)]] == [2, 2, 4]
    cfg = replace(
        ModelConfig.tiny(variant="full"),
        aux_target_size=6,
        aux_target_mode="token",
        aux_target_pixels=True,
        aux_target_past=True,
        aux_target_state=False,
        aux_target_latents=False,
    )
    est = TargetEstimator(cfg)
    assert not isinstance(est.pixel_net[0], torch.nn.PixelUnshuffle)
    assert cfg.frame_size == (64, 64)
    fine = replace(cfg, aux_target_image_size=(128, 128))
    big = TargetEstimator(fine)
    assert isinstance(big.pixel_net[0], torch.nn.PixelUnshuffle)
    convs = [m for m in big.pixel_net if isinstance(m, torch.nn.Conv2d)]
    k = 3 * (1 + cfg.history_count)
    assert convs[0].in_channels == 4 * (k + 2) and [c.stride[0] for c in convs] == [2, 2, 2, 1, 1]
    assert big.pixel_mlp[0].in_features == est.pixel_mlp[0].in_features == 128 * 8 * 8
    for p in big.pixel_mlp[-1].parameters():
        torch.nn.init.normal_(p)
    image = torch.rand(1, k, 128, 128)
    zeros, state = torch.zeros(1, 0, 1, *cfg.latent_grid), torch.zeros(1, 8)
    a = big(zeros, None, state, image)
    image[0, 0, 0, 1] += 1.0  # one pixel
    assert a.shape == (1, 6) and not torch.allclose(a, big(zeros, None, state, image))


def test_a_finer_pixel_view_asks_the_cameras_for_finer_frames(token_policy, tmp_path):
    """``aux_target_image_size``: the pixel branch reads the head at that size, the cameras render
    at it (``Policy.image_size``), the VAE's frame stays; the records of a rollout carry the
    finer frames the simulator rendered; the setting survives a save."""
    policy, _ = token_policy
    alone = pixels_alone(policy)
    fine = grow(alone, aux_target_image_size=(128, 128))
    # the new branch is drawn from grow's seed alone: the same call, the same weights
    torch.manual_seed(123)
    again, other = (
        grow(alone, aux_target_image_size=(128, 128)),
        grow(alone, seed=1, aux_target_image_size=(128, 128)),
    )
    conv = "action.target_estimator.pixel_net.1.weight"
    assert torch.equal(again.model.state_dict()[conv], fine.model.state_dict()[conv])
    assert not torch.equal(other.model.state_dict()[conv], fine.model.state_dict()[conv])
    assert alone.image_size == (64, 64) and fine.image_size == (128, 128)
    assert fine.cfg.frame_size == (64, 64) and fine.cfg.estimator_frame_size == (128, 128)
    est = fine.model.action.target_estimator
    k = 3 * (1 + fine.cfg.history_count)
    image = torch.rand(2, k, 128, 128)
    zeros = torch.zeros(2, 0, 1, *fine.cfg.latent_grid)
    out = est(zeros, None, torch.zeros(2, 8), image).detach()
    assert float(out.abs().max()) == 0.0  # a new branch, silent
    recs, _ = collect(fine, ["line_cube"], [20004], max_seconds=0.3, progress=False)
    assert recs.image.shape[1:] == (k, 128, 128)
    env = make_env("line_cube", seed=20004, cameras=fine.cameras, image_size=fine.image_size)
    env.reset(20004)
    first = env.render("head")
    env.close()
    np.testing.assert_array_equal(recs.image[0, :3].permute(1, 2, 0).numpy(), first)
    back = Policy.load(fine.save(tmp_path / "fine"))
    assert back.cfg.aux_target_image_size == (128, 128) and back.image_size == (128, 128)
    with pytest.raises(ValueError, match="aux_target_image_size"):
        replace(policy.cfg, aux_target_image_size=(128, 128))  # no pixel branch
    with pytest.raises(ValueError, match="aux_target_image_size"):
        replace(alone.cfg, aux_target_image_size=(127, 128))
    fine.cfg.check_frames((128, 128), "d")  # frames of its size, or finer, serve it
    fine.cfg.check_frames((256, 256), "d")
    alone.cfg.check_frames((64, 64), "d")  # no finer view asked for: any frames
    with pytest.raises(ValueError, match=r"d holds 64x64.*rerender --data d"):
        fine.cfg.check_frames((64, 64), "d", data="d")


def test_a_restarted_pixel_branch_is_silent_and_drawn_from_its_seed(token_policy):
    policy, _ = token_policy
    a, b = pixels_alone(policy), pixels_alone(policy)
    est = a.model.action.target_estimator
    for p in est.pixel_mlp[-1].parameters():  # a trained head: the estimate is not zero
        torch.nn.init.normal_(p)
    k = 3 * (1 + a.cfg.history_count)
    args = (torch.zeros(2, 0, 1, *a.cfg.latent_grid), None, torch.zeros(2, 8))
    image = torch.rand(2, k, *a.cfg.frame_size)
    assert float(est(*args, image).detach().abs().max()) > 0
    torch.manual_seed(11)
    before = torch.get_rng_state()
    restart_pixel_branch(a, seed=3)
    assert torch.equal(torch.get_rng_state(), before)  # the caller's generator is untouched
    restart_pixel_branch(b, seed=3)
    assert float(est(*args, image).detach().abs().max()) == 0.0
    for x, y in zip(est.parameters(), b.model.action.target_estimator.parameters(), strict=True):
        torch.testing.assert_close(x, y)
    with pytest.raises(ValueError, match="no pixel branch"):
        restart_pixel_branch(policy)


def test_a_transplanted_estimator_reads_as_the_donors_and_the_rest_stays_the_policys(
    token_policy, tmp_path
):
    policy, norm = token_policy
    donor = grow(pixels_alone(policy), aux_target_image_size=(128, 128))
    for p in donor.model.action.target_estimator.pixel_mlp[-1].parameters():  # not silent
        torch.nn.init.normal_(p)
    other = Policy.untrained(policy.cfg, seed=1)  # another action expert, the same units
    other.meta["aux_norm"] = norm.to_dict()
    new = transplant_estimator(other, donor)
    assert new.image_size == (128, 128) and new.cfg.aux_target_past
    assert not new.cfg.aux_target_latents and other.cfg.aux_target_latents  # other untouched
    k = 3 * (1 + new.cfg.history_count)
    args = (torch.zeros(2, 0, 1, *new.cfg.latent_grid), None, torch.zeros(2, 8))
    image = torch.rand(2, k, 128, 128)
    est, want = new.model.action.target_estimator, donor.model.action.target_estimator
    torch.testing.assert_close(est(*args, image), want(*args, image))
    mine, theirs = new.model.state_dict(), other.model.state_dict()
    rest = [k for k in theirs if not k.startswith("action.target_estimator.")]
    assert rest and all(torch.equal(mine[k], theirs[k]) for k in rest)
    given = donor.model.state_dict()
    assert any(not torch.equal(theirs[k], given[k]) for k in rest)  # two action experts
    assert new.meta["estimator_transplanted_from"] == "in memory"
    back = Policy.load(new.save(tmp_path / "new"))
    assert back.cfg.aux_target_image_size == (128, 128)
    torch.testing.assert_close(back.model.action.target_estimator(*args, image), want(*args, image))
    # another target normalisation or variant: the donor's estimate would read in other units
    wide = Policy.untrained(policy.cfg, seed=2)
    wide.meta["aux_norm"] = Normalizer(np.zeros(6), np.ones(6)).to_dict()
    with pytest.raises(ValueError, match="aux_norm"):
        transplant_estimator(wide, donor)
    static = Policy.untrained(policy.cfg.with_variant("static"), seed=0)
    static.meta["aux_norm"] = norm.to_dict()
    with pytest.raises(ValueError, match="variant"):
        transplant_estimator(static, donor)
    with pytest.raises(ValueError, match="not a token policy"):
        transplant_estimator(Policy.untrained(ModelConfig.tiny(variant="full")), donor)


def test_the_resolution_probe_fits_the_same_branch_at_two_sizes(token_policy, demo_root, tmp_path):
    """``scripts/probe_resolution.py``: the recorded 64 px frames as the policy's encoder builds
    them (the script checks), the finer ones re-rendered; one report row per size, resumed."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    policy, _ = token_policy
    folder = pixels_alone(policy).save(tmp_path / "pixels")
    out = tmp_path / "probe.json"
    script = Path(__file__).resolve().parents[2] / "scripts" / "probe_resolution.py"
    cmd = [sys.executable, str(script), "--data", str(demo_root), "--policy", str(folder)]
    cmd += ["--steps", "2", "--per-episode", "2", "--held-out", "0.5", "--workers", "1"]
    cmd += ["--threads", "1", "--out", str(out), "--sizes", "64", "128"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["states"] == 2 * 4 and set(report["sizes"]) == {"64", "128"}
    for row in report["sizes"].values():
        assert row["errors"]["all"]["n"] > 0 and np.isfinite(row["errors"]["all"]["position_cm"])
    assert report["sizes"]["128"]["parameters"] > report["sizes"]["64"]["parameters"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0 and json.loads(out.read_text())["sizes"] == report["sizes"]


def test_a_grown_wrist_branch_starts_silent_and_reads_the_wrist_camera(token_policy, demo_root):
    """``aux_target_wrist``: the policy's cameras gain the wrist, its rollouts' records carry the
    wrist frame after the head's channels, the branch starts silent (the estimate is the pixel
    branch's as before), once fitted it reads the wrist frame; a dataset without the wrist camera
    and records without its channels are refused by name."""
    from dwamlib.dataset import DemoDataset
    from dwamlib.train.data import LatentBatcher

    policy, _ = token_policy
    pix = grow(policy, aux_target_pixels=True)
    wrist = grow(pix, aux_target_wrist=True)
    assert pix.cameras == ("head",) and wrist.cameras == ("head", "wrist")
    recs, _ = collect(wrist, ["line_cube"], [20002], max_seconds=0.5, progress=False)
    assert recs.image.shape[1:] == (6, *wrist.cfg.frame_size)
    # records at every tick (an estimator of the pixels alone) carry the wrist frame last too
    alone_w = grow(pixels_alone(policy), aux_target_wrist=True)
    ticks, _ = collect_ticks(alone_w, ["line_cube"], [20002], max_seconds=0.5, progress=False)
    assert ticks.image.shape[1] == 3 * (2 + alone_w.cfg.history_count)
    torch.testing.assert_close(ticks.pixels()[:1, -3:], recs.pixels()[:1, 3:], atol=1 / 255, rtol=0)
    env = make_env("line_cube", seed=20002, cameras=wrist.cameras)
    env.reset(20002)
    want = wrist.encoder.frame_image(
        np.asarray(env.render("head"))[None], wrist=np.asarray(env.render("wrist"))[None]
    )
    env.close()
    torch.testing.assert_close(recs.pixels()[:1], want, atol=1 / 255, rtol=0)
    assert not torch.allclose(want[:, :3], want[:, 3:])  # the wrist sees another picture
    est_pix, est_wrist = pix.model.action.target_estimator, wrist.model.action.target_estimator
    img = recs.pixels()
    torch.testing.assert_close(
        est_wrist(recs.cond, None, recs.state, img),
        est_pix(recs.cond, None, recs.state, img[:, :3]),
    )
    # fit(only="wrist"): the wrist branch alone learns, the fitted branches stay as they are
    alone, many = grow(pix, aux_target_wrist=True), EstimatorRecords.cat([recs] * 4)
    before = {k: v.clone() for k, v in alone.model.action.target_estimator.state_dict().items()}
    fit(alone, many, steps=5, held_out=0.25, only="wrist", progress=False)
    after = alone.model.action.target_estimator.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("wrist_") for k in changed)
    with pytest.raises(ValueError, match="no wrist branch"):
        fit(pix, many, steps=1, only="wrist", progress=False)
    fit(wrist, many, steps=30, held_out=0.25, progress=False)
    other = torch.cat([img[:, :3], img[:, 3:].flip(-1)], 1)  # the same head frame, another wrist
    a = est_wrist(recs.cond, None, recs.state, img)
    assert not torch.allclose(a, est_wrist(recs.cond, None, recs.state, other))
    with pytest.raises(ValueError, match="wrist camera"):
        wrist.encoder.frame_image(np.zeros((1, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="frames of 3 channels, the estimator reads 6"):
        replace(recs, image=recs.image[:, :3]).for_estimator(wrist.cfg)
    # for an estimator without the wrist branch the records drop its channels (a control)
    assert torch.equal(recs.for_estimator(pix.cfg).image, recs.image[:, :3])
    with pytest.raises(ValueError, match="add-camera wrist"):
        LatentBatcher.for_policy(DemoDataset(demo_root, "train"), wrist)
    with pytest.raises(ValueError, match="aux_target_wrist"):
        replace(policy.cfg, aux_target_wrist=True)
