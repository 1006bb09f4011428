"""A multi-view policy end to end in the simulator: the wrist camera is mounted when asked for,
the runtime hands the policy every view it reads, and the layout survives a checkpoint."""

import numpy as np
import pytest

from dwamlib.deploy.simulated import sim_observation, simulate_execution
from dwamlib.model import ModelConfig
from dwamlib.policy import Policy
from dwamlib.sim import make_env


@pytest.fixture(scope="module")
def wrist_policy():
    return Policy.untrained(ModelConfig.tiny(variant="full", views=("head", "wrist")))


def test_asking_for_the_wrist_camera_mounts_it_and_it_rides_the_hand():
    env = make_env("line_cube", seed=0, cameras=("head", "wrist"))
    obs = env.reset(0)
    assert set(obs.images) == {"head", "wrist"}
    first_wrist, first_head = obs.images["wrist"].astype(int), obs.images["head"].astype(int)
    q = obs.state.copy()
    q[0] += 0.3  # turn the base joint: the hand (and its camera) swings over the table
    for _ in range(20):
        obs, _ = env.step(q)
    wrist_change = np.abs(obs.images["wrist"].astype(int) - first_wrist).mean()
    head_change = np.abs(obs.images["head"].astype(int) - first_head).mean()
    assert wrist_change > 3 * head_change  # the whole wrist view moves, the head sees the arm


def test_the_runtime_hands_a_policy_every_view_it_reads(wrist_policy):
    env = make_env("line_cube", seed=1, cameras=wrist_policy.cameras)
    env.reset(1)
    rendered = []

    def frame(c):
        rendered.append(c)
        return env.render(c)

    images, extra = sim_observation(wrist_policy, frame, env)
    assert list(images) == ["head", "wrist"] and rendered == ["head", "wrist"] and extra == {}
    with pytest.raises(KeyError, match=r"missing \['wrist'\]"):
        wrist_policy.query({"head": images["head"]}, env.state(), None, "pick")
    out, trace = simulate_execution(
        wrist_policy, env, execution="sync", latency=0.0, seed=1, max_seconds=1.0
    )
    assert len(trace.steps) == 20 and len(trace.chunks) >= 2  # queried with both views
    assert np.isfinite(np.asarray(trace.q)).all()


def test_the_layout_travels_with_the_checkpoint(wrist_policy, tmp_path):
    wrist_policy.save(tmp_path / "p")
    back = Policy.load(tmp_path / "p")
    assert back.cameras == ("head", "wrist") and back.cfg.latent_grid == (12, 8)
    assert back.camera == "head"
