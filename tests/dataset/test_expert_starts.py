"""The expert and the episode starts a collection records: the expert re-plans from its own
states, a jittered start leaves home, a held start watches before it intercepts."""

import numpy as np
import pytest

from dwamlib.dataset import CollectConfig
from dwamlib.dataset.collect import start_pose
from dwamlib.fr3 import HOME_Q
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
