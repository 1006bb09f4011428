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


def _relabel_untrained(tmp_path, demos, **kw):
    """``demos`` line_cube demonstrations and one rollout of an untrained policy (it holds near
    home: it fails) merged into ``tmp_path / "merged"``; returns the summary and the folder."""
    base = tmp_path / "demos"
    collect(["line_cube"], demos, base, cfg=CollectConfig(), workers=1, progress=False)
    policy = Policy.untrained(seed=0).save(tmp_path / "policy")
    out = tmp_path / "merged"
    return merge_relabelled(
        base, policy, ["line_cube"], 1, out, workers=1, progress=False, **kw
    ), out


def test_a_relabelled_rollout_is_merged_with_the_demonstrations(tmp_path):
    summary, out = _relabel_untrained(tmp_path, 2, max_seconds=1.5)
    assert summary["relabelled"] == 1 and summary["episodes"] == 3
    ds = DemoDataset(out, "all")
    names = [e["name"] for e in ds.entries]
    assert "line_cube_s100000" in names  # kept although the untrained policy failed
    ep, em = ds[names.index("line_cube_s100000")]
    assert ep.meta["relabelled"] and not ep.meta["success"] and len(em) == len(ep) == 30
    # the labels are the expert's, not what the (near-still) untrained policy executed
    moved = np.abs(ep.action[:, :7] - ep.state[:, :7]).max()
    assert moved > 0.01


def test_relabelled_labels_hold_where_the_demonstrations_hold(tmp_path):
    """``lever.py relabel``: rollouts of every task, recorded as the base was; their first
    0.4 s labelled with the start pose where the demonstrations hold it."""
    import subprocess
    import sys
    from pathlib import Path

    from dwamlib.dataset.collect import collect_config_of

    base = tmp_path / "hold"
    collect(["line_cube"], 1, base, cfg=CollectConfig(hold_start=0.4), workers=1, progress=False)
    assert collect_config_of(DemoDataset(base, "all").manifest) == CollectConfig(hold_start=0.4)
    policy = Policy.untrained(seed=0).save(tmp_path / "policy")
    out = tmp_path / "merged"
    lever = Path(__file__).resolve().parents[2] / "scripts" / "lever.py"
    args = ["relabel", "--policy", str(policy), "--data", str(base), "--out", str(out)]
    args += ["--episodes", "1", "--workers", "1", "--max-seconds", "1"]
    res = subprocess.run([sys.executable, str(lever), *args], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    ds = DemoDataset(out, "all")
    assert ds.manifest["hold_start"] == 0.4  # recorded as the base was
    assert len(ds.entries) == 1 + 12  # the base episode and one rollout per task
    ep, _ = ds[[e["name"] for e in ds.entries].index("line_cube_s100000")]
    start = np.r_[ep.state[0, :7], 1.0]
    # the first 0.4 s are labelled with the start pose, as the demonstrations' hold is
    np.testing.assert_allclose(ep.action[:8], start[None].repeat(8, 0), atol=1e-6)
    assert np.abs(ep.action[8:, :7] - ep.state[8:, :7]).max() > 0.01  # then the expert's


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


def test_the_expert_takes_over_from_the_policys_state(tmp_path):
    """``takeover``: the policy drives until the tick, the expert from there; the stored
    actions from then on are the ones executed (the expert grasps from the state the untrained
    policy left), and the episode's windows start at the tick."""
    summary, out = _relabel_untrained(tmp_path, 1, takeover=6)
    assert summary["relabelled"] == 1
    ds = DemoDataset(out, "all")
    i = [e["name"] for e in ds.entries].index("line_cube_s100000")
    assert ds.entries[i]["train_from"] == 6 and ds.train_from()[i] == 6
    ep, _ = ds[i]
    assert ep.meta["takeover"] == 6 and ep.meta["success"]  # the expert grasped
    still = np.abs(ep.state[6, :7] - ep.state[0, :7]).max()  # the untrained policy barely moved
    assert still < 0.05 < np.abs(ep.state[-1, :7] - ep.state[6, :7]).max()


def test_a_takeover_is_refused_where_it_cannot_label(tmp_path):
    from dwamlib.dataset.relabel import check_takeover, record_relabelled_episode

    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="takeover must be a control tick"):
            check_takeover(bad)
    with pytest.raises(ValueError, match="expert_share"):
        check_takeover(24, expert_share=0.5)
    with pytest.raises(ValueError, match="start hold"):  # the labels there are the start pose
        check_takeover(7, cfg=CollectConfig(hold_start=0.4))
    check_takeover(8, cfg=CollectConfig(hold_start=0.4))  # the first tick past the hold
    policy = Policy.untrained(seed=0).save(tmp_path / "policy")
    with pytest.raises(ValueError, match="start hold"):
        record_relabelled_episode(policy, "line_cube", 0, CollectConfig(hold_start=0.4), takeover=4)


def test_a_policy_of_finer_frames_is_not_relabelled_onto_coarser_ones(tmp_path):
    from dataclasses import replace

    from dwamlib.dataset.relabel import record_relabelled_episode
    from dwamlib.model.config import ModelConfig

    cfg = replace(
        ModelConfig.tiny(variant="full"),
        aux_target_size=6,
        aux_target_mode="token",
        aux_target_pixels=True,
        aux_target_image_size=(128, 128),
    )
    policy = Policy.untrained(cfg, seed=0)
    policy.meta["aux_norm"] = {"mean": [0.0] * 6, "std": [1.0] * 6}
    folder = policy.save(tmp_path / "fine")
    with pytest.raises(ValueError, match="rerender"):
        record_relabelled_episode(folder, "line_cube", 0, CollectConfig(hold_start=0.4))
