"""Demonstrations: round trip, resumable collection, window sampling, batches."""

import json
import os

import numpy as np
import pytest

from dwamlib.dataset import (
    BatchConfig,
    CollectConfig,
    DemoDataset,
    WindowSampler,
    collect,
    derive_motion,
    load_episode,
    make_batch,
    record_episode,
    save_episode,
    split_of,
)
from dwamlib.motion import EpisodeMotion, MotionConfig, MotionHistory, motion_observation

CFG = CollectConfig(image_size=(32, 32), cameras=("head", "side"))


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(["tt_cube", "line_cube"], 3, out, cfg=CFG, workers=1, progress=False)
    return out


def test_episode_round_trip(tmp_path):
    ep = record_episode("tt_ball", 4, CFG)
    assert ep.success and ep.meta["task"] == "tt_ball" and ep.meta["seed"] == 4
    assert ep.images["head"].shape[1:] == (32, 32, 3)
    assert np.all(np.diff(ep.time) > 0) and ep.time[1] - ep.time[0] == pytest.approx(0.05)
    path = save_episode(tmp_path / "ep.npz", ep)
    back = load_episode(path)
    for c in ep.images:
        np.testing.assert_array_equal(back.images[c], ep.images[c])
    np.testing.assert_array_equal(back.action, ep.action)
    np.testing.assert_array_equal(back.qpos, ep.qpos)
    np.testing.assert_array_equal(back.time, ep.time)
    assert back.meta == json.loads(json.dumps(ep.meta))


def test_corrupt_episode_raises_naming_the_file(tmp_path):
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="broken.npz"):
        load_episode(bad)


def test_collection_writes_a_dataset(dataset_dir):
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    assert len(manifest["episodes"]) == 6
    assert all(e["success"] for e in manifest["episodes"])
    assert (dataset_dir / "descriptor_stats.json").exists()
    assert len(list((dataset_dir / "motion").glob("*.npz"))) == 6


def test_interrupted_collection_resumes(tmp_path):
    out = tmp_path / "demos"
    collect(["tt_snack"], 2, out, cfg=CFG, workers=1, progress=False)
    first = out / "episodes" / "tt_snack_s000000.npz"
    stamp = first.stat().st_mtime_ns
    # an interrupted run leaves a half-written temporary file and no episode 2
    (out / "episodes" / ".tt_snack_s000002.npz.abc.tmp").write_bytes(b"half")
    summary = collect(["tt_snack"], 3, out, cfg=CFG, workers=1, progress=False)
    assert summary["collected"] == 1 and summary["skipped"] == 2
    assert first.stat().st_mtime_ns == stamp  # finished episodes untouched
    assert load_episode(out / "episodes" / "tt_snack_s000002.npz").seed == 2
    # a truncated episode is recollected, not trusted
    second = out / "episodes" / "tt_snack_s000001.npz"
    second.write_bytes(second.read_bytes()[:100])
    summary = collect(["tt_snack"], 3, out, cfg=CFG, workers=1, progress=False)
    assert summary["collected"] == 1
    assert load_episode(second).seed == 1


def test_split_keeps_ambiguous_pairs_together():
    splits = [split_of(s) for s in range(40)]
    assert all(splits[2 * k] == splits[2 * k + 1] for k in range(20))
    assert splits.count("validation") == 4


def test_window_sampler_draws_without_replacement_and_shards():
    lengths = np.array([30, 50, 7])
    s = WindowSampler(lengths, 10, seed=1)
    items = s.epoch_items(0)
    assert len(items) == 10 + 10 + 7 == len(s)
    for i, n in enumerate(lengths):
        steps = [t for e, t in items if e == i]
        assert len(set(steps)) == len(steps) == min(10, n) and max(steps) < n
    assert items != s.epoch_items(1)
    ranks = [
        WindowSampler(lengths, 10, seed=1, rank=r, world_size=2).epoch_items(0) for r in (0, 1)
    ]
    assert not set(ranks[0]) & set(ranks[1]) and len(ranks[0]) == len(ranks[1]) == 13
    with pytest.raises(ValueError, match="rank"):
        WindowSampler(lengths, rank=2, world_size=2)


def test_fixed_windows_keep_the_set_and_change_the_order():
    lengths = np.array([30, 50, 7])
    fixed = WindowSampler(lengths, 10, seed=1, resample=False)
    e0, e1 = fixed.epoch_items(0), fixed.epoch_items(1)
    assert set(e0) == set(e1) and e0 != e1  # bounded: the same 27 windows, reshuffled
    assert len(set().union(*(fixed.epoch_items(e) for e in range(5)))) == 27
    free = WindowSampler(lengths, 10, seed=1)
    assert len(set().union(*(free.epoch_items(e) for e in range(5)))) > 27


def test_windows_past_a_first_step_skip_the_start_hold():
    lengths = np.array([30, 50, 7, 3])
    s = WindowSampler(lengths, 10, seed=1, first_step=8, resample=False)
    items = s.epoch_items(0)
    # 22 and 42 steps from step 8 on; the 7- and 3-step episodes keep their last step alone
    assert len(items) == 10 + 10 + 1 + 1 == len(s)
    for i, n in enumerate(lengths):
        steps = [t for e, t in items if e == i]
        assert len(set(steps)) == len(steps) and min(steps) >= min(8, n - 1) and max(steps) < n
    assert [t for e, t in items if e >= 2] in ([6, 2], [2, 6])
    with pytest.raises(ValueError, match="first_step"):
        WindowSampler(lengths, first_step=-1)


def test_batches_carry_the_model_inputs(dataset_dir):
    ds = DemoDataset(dataset_dir)
    assert len(ds) == 6 and ds.descriptor_stats is not None
    ep, _ = ds[0]
    n = len(ep)
    items = [(0, 0), (0, n - 3), (1, 20)]
    b = make_batch(ds, items, BatchConfig(chunk=16, future_frames=4, cameras=("head", "side")))
    assert b["images"].shape == (3, 2, 32, 32, 3)
    assert b["flow_rgb"].shape == (3, 4, 64, 64, 3) and b["features"].shape == (3, 4, 12)
    assert b["actions"].shape == (3, 16, 8) and b["state"].shape == (3, 8)
    np.testing.assert_array_equal(b["actions"][1, :3], ep.action[n - 3 :])
    np.testing.assert_array_equal(b["actions"][1, 3:], np.repeat(ep.action[-1:], 13, 0))
    assert b["action_mask"][1].sum() == 3 and b["action_mask"][0].all()
    assert b["future"].shape == (3, 4, 2, 32, 32, 3)  # (B, F, V, H, W, 3): every view's future
    np.testing.assert_array_equal(b["future"][0, 0, 0], ep.images["head"][4])
    ep1, _ = ds[1]
    np.testing.assert_array_equal(b["future"][2, 1, 1], ep1.images["side"][min(28, len(ep1) - 1)])
    assert not b["interval_valid"][0].any()  # step 0: nothing before the episode
    # the stored history equals recomputing it from the frames
    offline = motion_observation(ep.images["head"], ep.time, n - 3, MotionConfig())
    np.testing.assert_array_equal(b["flow_rgb"][1], offline.flow_rgb)
    np.testing.assert_allclose(b["features"][1], offline.features)
    assert np.isfinite(b["features_std"]).all()


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="dwamlib collect"):
        DemoDataset(tmp_path)
    assert os.path.isdir(tmp_path)


def test_past_frames_at_training_equal_the_streaming_history(dataset_dir):
    """The rgb_history control sees the same past frames in training and on the robot."""
    ds = DemoDataset(dataset_dir)
    ep, _ = ds[1]
    steps = [0, 3, 9, 21, len(ep) - 1]
    b = make_batch(ds, [(1, t) for t in steps])
    hist = MotionHistory(ds.motion_cfg, keep_rgb=True)
    frames = ep.images[ds.flow_camera]
    for t in range(len(ep)):
        hist.push(frames[t], ep.time[t])
        if t in steps:
            obs = hist.observation()
            np.testing.assert_array_equal(obs.past_rgb, b["past_rgb"][steps.index(t)])
    # at step 9 (K = 4, Delta = 4) the interval starts are -7, -3, 1, 5: two black, two frames
    j = steps.index(9)
    assert not b["past_rgb"][j, :2].any()
    np.testing.assert_array_equal(b["past_rgb"][j, 2:], frames[[1, 5]])
    plain = MotionHistory(ds.motion_cfg)
    plain.push(frames[0], ep.time[0])
    assert plain.observation().past_rgb is None


def test_derived_motion_recomputes_the_history_on_the_same_episodes(dataset_dir, tmp_path):
    mcfg = MotionConfig(history_count=2, policy_stride=2)
    out = tmp_path / "k2d2"
    summary = derive_motion(dataset_dir, out, mcfg, workers=1, progress=False)
    assert summary["computed"] == summary["episodes"] == 6
    assert (out / "episodes").is_symlink()  # linked, not copied
    ds = DemoDataset(out)
    assert ds.motion_cfg == mcfg and ds.descriptor_stats is not None
    ep, em = ds[0]
    t = len(ep) - 1
    offline = motion_observation(ep.images["head"], ep.time, t, mcfg)
    obs = em.observation(t)
    assert obs.flow_rgb.shape[0] == 2
    np.testing.assert_array_equal(obs.flow_rgb, offline.flow_rgb)
    np.testing.assert_allclose(obs.features, offline.features)
    np.testing.assert_array_equal(obs.intervals, [[t - 4, t - 2], [t - 2, t]])
    # the statistics differ from the source's (another stride), and the source is untouched
    src = DemoDataset(dataset_dir)
    assert src.motion_cfg == MotionConfig()
    assert not np.allclose(ds.descriptor_stats.mean, src.descriptor_stats.mean)
    EpisodeMotion.load(dataset_dir / "motion" / f"{ds.entries[0]['name']}.npz", MotionConfig())
    # resumable: a second call computes nothing
    assert derive_motion(dataset_dir, out, mcfg, workers=1, progress=False)["computed"] == 0
    with pytest.raises(FileNotFoundError, match="dwamlib dataset"):
        derive_motion(tmp_path / "nothing", tmp_path / "x", mcfg)


def test_rerendered_frames_equal_the_recorded_ones():
    """Re-rendered from the recorded qpos at the recorded size, an episode's frames are the ones
    it recorded: exactly at the reset, and after a step up to the edge pixels of the physics
    substep (2 ms) the simulator's frames lag its qpos; at another size they are that size."""
    from dwamlib.dataset.rerender import rerender

    ep = record_episode("line_car", 3, CFG)
    for cam in ("head", "side"):
        again = rerender(ep, cam, (32, 32)).astype(int)
        rec = ep.images[cam].astype(int)
        np.testing.assert_array_equal(again[0], rec[0])
        close = (np.abs(again - rec).max(-1) <= 8).mean()
        assert close > 0.99, (cam, close)
        # not the same frames shifted by a step: the frames move
        assert (np.abs(again[1:] - rec[:-1]).max(-1) <= 8).mean() < close
    fine = rerender(ep, "head", (64, 48), [0, len(ep) - 1])
    assert fine.shape == (2, 64, 48, 3) and fine.dtype == np.uint8
    with pytest.raises(IndexError, match="outside"):
        rerender(ep, "head", (32, 32), [len(ep)])
    ep.qpos = ep.qpos[:, :-1]
    with pytest.raises(ValueError, match="another scene"):
        rerender(ep, "head", (32, 32), [0])


def test_a_rerendered_dataset_serves_the_same_episodes_at_the_new_size(dataset_dir, tmp_path):
    from dwamlib.__main__ import main

    out = tmp_path / "fine"
    args = ["rerender", "--data", str(dataset_dir), "--out", str(out), "--image-size", "48"]
    assert main([*args, "--cameras", "head", "--workers", "1"]) in (0, None)
    src, fine = DemoDataset(dataset_dir, "all"), DemoDataset(out, "all")
    assert len(fine) == len(src) and fine.manifest["image_size"] == [48, 48]
    assert fine.manifest["cameras"] == ["head"] and fine.flow_camera == src.flow_camera
    (ep0, em0), (ep1, em1) = src[0], fine[0]
    assert ep1.images["head"].shape == (len(ep0), 48, 48, 3) and "side" not in ep1.images
    np.testing.assert_array_equal(ep1.qpos, ep0.qpos)
    np.testing.assert_array_equal(ep1.action, ep0.action)
    np.testing.assert_array_equal(em1.observation(5).features, em0.observation(5).features)
    # resumed: nothing rendered again
    from dwamlib.dataset.rerender import rerender_dataset

    again = rerender_dataset(dataset_dir, out, (48, 48), cameras=("head",), progress=False)
    assert again["rendered"] == 0 and again["episodes"] == len(src.manifest["episodes"])
    with pytest.raises(ValueError, match="flow camera"):
        rerender_dataset(dataset_dir, tmp_path / "x", (48, 48), cameras=("side",))


def test_an_added_camera_joins_the_episodes_and_keeps_their_digests(dataset_dir, tmp_path):
    """``rerender --add-camera wrist``: the wrist camera's frames rendered from the recorded qpos
    beside the episodes, which are linked, not copied: the same digests (so the cached latents
    serve), the recorded cameras as they were, the wrist's frames those of ``rerender`` and in the
    batches of a layout that asks for them."""
    from dwamlib.__main__ import main
    from dwamlib.dataset import BatchConfig, make_batch
    from dwamlib.dataset.rerender import add_cameras, rerender

    out = tmp_path / "wrist"
    args = ["rerender", "--data", str(dataset_dir), "--out", str(out), "--add-camera", "wrist"]
    assert main([*args, "--workers", "1"]) in (0, None)
    src, both = DemoDataset(dataset_dir, "all"), DemoDataset(out, "all")
    assert both.manifest["cameras"] == [*src.manifest["cameras"], "wrist"]
    assert both.episode_digests() == src.episode_digests()
    assert both.fingerprint() == src.fingerprint()
    (ep0, _), (ep1, _) = src[1], both[1]
    for cam in src.manifest["cameras"]:
        np.testing.assert_array_equal(ep1.images[cam], ep0.images[cam])
    np.testing.assert_array_equal(
        ep1.images["wrist"], rerender(ep0, "wrist", ep0.images["head"].shape[1:3])
    )
    assert not np.array_equal(ep1.images["wrist"][0], ep1.images["head"][0])
    b = make_batch(both, [(1, 3), (0, 2)], BatchConfig(cameras=("head", "wrist")))
    np.testing.assert_array_equal(b["images"][0, 1], ep1.images["wrist"][3])
    assert make_batch(both, [(1, 3)])["images"].shape[1] == 1  # the head alone by default
    # resumed: nothing rendered again; a recorded camera is not added again
    assert add_cameras(dataset_dir, out, ("wrist",), progress=False)["rendered"] == 0
    with pytest.raises(ValueError, match="records the cameras"):
        add_cameras(dataset_dir, tmp_path / "x", ("head",))
    with pytest.raises(SystemExit, match="--image-size"):
        main(["rerender", "--data", str(dataset_dir), "--out", str(tmp_path / "y")])
