"""On-policy relabelling: the policy drives, the expert labels, the merged dataset trains."""

import numpy as np
import pytest

from dwamlib.dataset import CollectConfig, DemoDataset, collect
from dwamlib.dataset.collect import start_pose
from dwamlib.dataset.relabel import merge_relabelled
from dwamlib.fr3 import HOME_Q
from dwamlib.policy import Policy
from dwamlib.sim import make_env
from dwamlib.sim.expert import ScriptedExpert


def test_expert_re_planning_from_its_own_states_still_succeeds():
    env = make_env("line_cube", cameras=())
    obs = env.reset(0)
    expert = ScriptedExpert(env)
    expert.reset()
    while True:
        expert.resync()
        obs, info = env.step(expert.act(obs))
        if info.done:
            break
    assert info.success
    env.close()


def test_a_relabelled_rollout_is_merged_with_the_demonstrations(tmp_path):
    base = tmp_path / "demos"
    collect(["line_cube"], 2, base, cfg=CollectConfig(), workers=1, progress=False)
    policy = Policy.untrained(seed=0).save(tmp_path / "policy")  # holds near home: fails
    out = tmp_path / "merged"
    summary = merge_relabelled(
        base, policy, ["line_cube"], 1, out, workers=1, progress=False, max_seconds=1.5
    )
    assert summary["relabelled"] == 1 and summary["episodes"] == 3
    ds = DemoDataset(out, "all")
    names = [e["name"] for e in ds.entries]
    assert "line_cube_s100000" in names  # kept although the untrained policy failed
    ep, em = ds[names.index("line_cube_s100000")]
    assert ep.meta["relabelled"] and not ep.meta["success"] and len(em) == len(ep) == 30
    # the labels are the expert's, not what the (near-still) untrained policy executed
    moved = np.abs(ep.action[:, :7] - ep.state[:, :7]).max()
    assert moved > 0.01


def test_start_jitter_varies_the_start_and_zero_keeps_home():
    assert start_pose(3, 0.0) is None
    a, b = start_pose(3, 0.2), start_pose(4, 0.2)
    assert not np.allclose(a, b) and np.allclose(a, start_pose(3, 0.2))
    env = make_env("line_cube", cameras=())
    obs = env.reset(3, a)
    assert np.allclose(obs.state[:7], a, atol=1e-6) and not np.allclose(obs.state[:7], HOME_Q)
    env.close()


def test_a_held_start_demonstration_watches_then_intercepts():
    from dwamlib.dataset.collect import record_episode

    ep = record_episode("line_cube", 3, CollectConfig(cameras=("head",), hold_start=0.4))
    assert ep.meta["success"]
    # 8 steps holding the start pose, gripper open, while the target moves on
    np.testing.assert_allclose(ep.action[:8], np.r_[ep.state[0, :7], 1.0][None].repeat(8, 0))
    np.testing.assert_allclose(ep.state[7, :7], ep.state[0, :7], atol=2e-3)
    assert np.linalg.norm(ep.privileged[8, :2] - ep.privileged[0, :2]) > 0.01
    assert np.abs(ep.action[8, :7] - ep.action[0, :7]).max() > 1e-3  # then the expert moves
    with pytest.raises(ValueError, match="hold_start"):
        record_episode("line_cube", 3, CollectConfig(cameras=("head",), hold_start=-1.0))
