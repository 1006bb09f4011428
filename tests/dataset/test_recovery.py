"""Recovery demonstrations: the expert's first attempt misses on purpose, the expert recovers,
and training windows start where the miss ends (``CollectConfig.miss_first``)."""

import json

import numpy as np
import pytest

from dwamlib.dataset import CollectConfig, DemoDataset, WindowSampler, collect, record_episode
from dwamlib.dataset.collect import miss_offset

CFG = CollectConfig(image_size=(32, 32), cameras=("head", "side"), hold_start=0.4)
MISS = CollectConfig(image_size=(32, 32), cameras=("head", "side"), hold_start=0.4, miss_first=0.05)


def test_the_first_attempt_misses_by_the_offset_and_the_expert_recovers():
    from dwamlib.sim import make_env
    from dwamlib.sim.expert import ScriptedExpert

    offset = miss_offset(60000, 0.05)
    assert np.isclose(np.linalg.norm(offset), 0.05) and offset[2] == 0.0
    assert miss_offset(60000, 0.0) is None
    with pytest.raises(ValueError, match="miss_first"):
        miss_offset(1, -0.01)
    env = make_env("line_cube", image_size=(32, 32), cameras=("head",))
    obs = env.reset(seed=60000)
    expert = ScriptedExpert(env, miss_offset=offset)
    expert.reset()
    gaps, grasped = [], False
    for _ in range(200):
        a = expert.act(obs)
        if a[7] == 0.0 and expert.attempts == 0:  # closing on the first attempt
            target, _ = env.predict_target(0.0)
            gaps.append(np.linalg.norm((env.ee_position() - target)[:2]))
        obs, info = env.step(a)
        grasped |= env.grasped()
        if info.done:
            break
    env.close()
    # it closed about 5 cm off the target, missed, and got it on a later attempt
    assert gaps and 0.035 < np.median(gaps) < 0.065
    assert expert.attempts >= 1 and info.success and grasped
    with pytest.raises(ValueError, match="miss_offset"):
        ScriptedExpert(env, miss_offset=np.zeros(2))


def test_a_recovery_episode_trains_from_the_missed_lift():
    plain = record_episode("line_cube", 60000, CFG)
    ep = record_episode("line_cube", 60000, MISS)
    assert "train_from" not in plain.meta
    assert ep.success and len(ep) > len(plain) + 20  # the retry takes its time
    k = ep.meta["train_from"]
    grip = ep.action[:, 7]
    hold = 8  # 0.4 s at 20 Hz
    assert np.all(grip[:hold] == 1.0)
    closes = np.flatnonzero(np.diff(grip) < 0) + 1  # the steps at which the gripper shuts
    opens = np.flatnonzero(np.diff(grip) > 0) + 1
    # shut before train_from (the missed attempt), open again after it, shut a second time
    assert len(closes) == 2 and closes[0] < k < opens[0] < closes[1]
    assert np.all(grip[closes[0] : k] == 0.0)


def test_windows_start_at_each_episodes_own_first_step():
    lengths = np.array([30, 50, 7])
    s = WindowSampler(lengths, 10, seed=1, first_step=np.array([0, 40, 2]), resample=False)
    items = s.epoch_items(0)
    assert len(items) == 10 + 10 + 5 == len(s)
    first = {i: min(t for e, t in items if e == i) for i in range(3)}
    assert first[1] >= 40 and first[2] >= 2
    assert sorted(t for e, t in items if e == 1) == list(range(40, 50))
    with pytest.raises(ValueError, match="first_step"):
        WindowSampler(lengths, first_step=np.array([0, -1, 0]))


def test_recovery_runs_join_a_base_and_keep_their_first_steps(tmp_path):
    base, out = tmp_path / "base", tmp_path / "rec"
    collect(["line_cube"], 1, base, cfg=CFG, workers=1, progress=False, seed_offset=60002)
    collect(
        ["line_cube"], 1, out, cfg=MISS, workers=1, progress=False, seed_offset=60001, base=base
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["miss_first"] == 0.05 and manifest["hold_start"] == 0.4
    entries = {e["seed"]: e for e in manifest["episodes"]}
    assert set(entries) == {60002, 60001}
    # the linked base comes first (although its name sorts later): a merge with a base that
    # is no merge itself begins with the base's episodes, in its order
    assert [e["seed"] for e in manifest["episodes"]] == [60002, 60001]
    assert (out / "episodes" / f"{entries[60002]['name']}.npz").is_symlink()
    assert "train_from" not in entries[60002] and entries[60001]["train_from"] > 20
    ds = DemoDataset(out, "all")
    assert sorted(ds.train_from()) == [0, entries[60001]["train_from"]]
    # the references draw their samples as the policies draw their windows
    from dwamlib.baselines.data import load_steps
    from dwamlib.baselines.train import fixed_window_steps

    steps = load_steps(out, "all")
    assert sorted(set(steps.train_from)) == [0, entries[60001]["train_from"]]
    pool = fixed_window_steps(steps, 1000)  # more than any episode has: every allowed step
    k, n = entries[60001]["train_from"], entries[60001]["steps"]
    assert list(steps.step[pool][steps.train_from[pool] > 0]) == list(range(k, n))
    assert len(pool) == entries[60002]["steps"] + n - k
    # an episode whose first attempt grasped all the same has no window: it is left out
    manifest["episodes"][1]["train_from"] = manifest["episodes"][1]["steps"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert len(DemoDataset(out, "all")) == 1
    # a base recorded otherwise is refused, naming the setting
    other = CollectConfig(image_size=(48, 48), cameras=("head", "side"), miss_first=0.05)
    with pytest.raises(ValueError, match="image_size"):
        collect(["line_cube"], 1, tmp_path / "x", cfg=other, workers=1, progress=False, base=base)
    # demonstrations from varied start poses join it too (the start pose varies the episodes,
    # not the scene, cameras or motion); joining the merge, itself linking base, lists its
    # episodes in its order (base's first although its name sorts later), then the new one
    jit = CollectConfig(
        image_size=(32, 32), cameras=("head", "side"), hold_start=0.4, start_jitter=0.15
    )
    collect(
        ["line_cube"],
        1,
        tmp_path / "jit",
        cfg=jit,
        workers=1,
        progress=False,
        seed_offset=60003,
        base=out,
    )
    joined = json.loads((tmp_path / "jit" / "manifest.json").read_text())
    assert [e["seed"] for e in joined["episodes"]] == [60002, 60001, 60003]
    assert joined["start_jitter"] == 0.15
