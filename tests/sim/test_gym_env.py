"""The suite as gymnasium environments: registration, gymnasium's own checker, the evaluator's
episodes bit for bit, the end of an episode, the real-time clock, bad input."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import dwamlib
from dwamlib.choices import GYM_IDS
from dwamlib.deploy import LeRobotInterface, simulate_execution
from dwamlib.eval.gym import run_gym_episode, score_suite
from dwamlib.fr3 import HOME_Q, PRIVILEGED_FIELDS, Q_MAX, Q_MIN, clip_command
from dwamlib.policy import Policy
from dwamlib.rollout import load_any_policy, summarise
from dwamlib.sim import TASKS, make_env

HOLD = np.r_[HOME_Q, 1.0]


def test_every_task_is_registered_under_the_dwamlib_namespace():
    assert set(GYM_IDS) == set(TASKS)
    assert GYM_IDS["tt_cube"] == "dwamlib/TTCube-v0"
    assert GYM_IDS["complex_cube_a"] == "dwamlib/ComplexCubeA-v0"
    dwamlib.register_envs()  # a second registration changes nothing
    for task, env_id in GYM_IDS.items():
        spec = gymnasium.spec(env_id)
        assert spec.kwargs["task"] == task and spec.max_episode_steps == 600


@pytest.mark.parametrize("task", list(TASKS))
def test_gymnasiums_checker_passes_for_every_task(task):
    env = gymnasium.make(GYM_IDS[task], render_mode="rgb_array", image_size=(32, 32))
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=3)
    assert set(obs) == {"pixels", "agent_pos"} and set(obs["pixels"]) == {"head", "side"}
    assert info["task"] in TASKS[task].instructions and info["is_success"] is False
    assert env.render().shape == (240, 320, 3)
    env.close()


def test_spaces_are_the_fr3_limits():
    env = gymnasium.make("dwamlib/LineCube-v0", obs_type="pixels_agent_pos_state")
    a = env.action_space
    np.testing.assert_allclose(a.low, np.r_[Q_MIN, 0.0].astype(np.float32))
    np.testing.assert_allclose(a.high, np.r_[Q_MAX, 1.0].astype(np.float32))
    obs, _ = env.reset(seed=0)
    assert obs["environment_state"].shape == (len(PRIVILEGED_FIELDS),)
    assert env.observation_space.contains(obs)
    env.close()


def _evaluator(policy, task, seed, seconds):
    env = make_env(task, seed=seed, cameras=policy.cameras, image_size=policy.image_size)
    out, trace = simulate_execution(
        policy,
        env,
        execution="sync",
        latency=0.0,
        seed=seed,
        max_seconds=seconds,
        generator=torch.Generator().manual_seed(seed),
    )
    env.close()
    return out, np.asarray(trace.q)


def _gym(policy, task, seed, seconds, obs_type):
    env = gymnasium.make(
        GYM_IDS[task],
        obs_type=obs_type,
        cameras=policy.cameras or ("head",),
        image_size=policy.image_size,
    )
    out = run_gym_episode(LeRobotInterface(policy), env, seed, max_seconds=seconds)
    # the commands the simulator executed: the actions through the FR3 limits per period
    env.reset(seed=seed)
    executed, last = [], np.asarray(env.unwrapped.sim.state()[:7], np.float64)
    for a in out["actions"]:
        last = clip_command(a[:7], last)[0]
        executed.append(last)
    env.close()
    return out, np.asarray(executed)


@pytest.mark.parametrize(
    "which, task, seed, seconds, obs_type",
    [
        ("oracle_state", "line_cube", 10000, 8.0, "state"),  # grasps in 2.5 s
        ("bc_image", "tt_cube", 10001, 3.0, "pixels_agent_pos"),
        ("untrained", "line_car", 10002, 3.0, "pixels_agent_pos"),  # flow history + descriptors
    ],
)
def test_a_gymnasium_episode_is_the_evaluators_episode(which, task, seed, seconds, obs_type):
    """The same seed, policy and sampler seed: the same commands bit for bit, the same
    success and manipulation score (the evaluator's synchronous protocol, frozen clock)."""
    if which == "untrained":
        policy = Policy.untrained(seed=0).with_hold_start(0.2)
    else:
        policy = load_any_policy(f"data/references/{which}")
    ev, ev_q = _evaluator(policy, task, seed, seconds)
    gy, gy_q = _gym(policy, task, seed, seconds, obs_type)
    assert len(gy_q) == len(ev_q) > 0
    np.testing.assert_array_equal(gy_q, ev_q)
    assert gy["success"] == ev["success"]
    assert gy["manipulation_score"] == ev["manipulation_score"]
    if which == "oracle_state":
        assert gy["success"] and gy["return"] == 1.0


def _hold_to_the_end(env_id):
    env = gymnasium.make(env_id, obs_type="state").unwrapped
    env.reset(seed=0)
    rewards, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        _, r, terminated, truncated, info = env.step(HOLD)
        rewards += r
        steps += 1
    return env, terminated, truncated, steps, rewards, info


def test_the_episode_ends_as_the_simulators_does():
    # holding at home beside the turntable never grasps: the 30 s limit truncates, no reward
    env, terminated, truncated, steps, rewards, info = _hold_to_the_end("dwamlib/TTCube-v0")
    assert truncated and not terminated and steps == 600 and rewards == 0.0
    assert not info["is_success"] and info["failure_reason"] == "other"
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(HOLD)
    # the car drives out of the workspace: the episode terminates early (tracking loss)
    _, terminated, truncated, steps, _, info = _hold_to_the_end("dwamlib/LineCar-v0")
    assert terminated and not truncated and steps < 600
    assert info["failure_reason"] == "tracking_loss"


def test_the_realtime_clock_advances_the_world_while_the_arm_holds():
    env = gymnasium.make("dwamlib/TTBall-v0", obs_type="state", clock="realtime").unwrapped
    obs, _ = env.reset(seed=1)
    info = env.advance(1.0)
    assert info["time"] == pytest.approx(1.0)
    moved = env.sim.privileged_state()[:3] - obs["environment_state"][:3]
    assert np.linalg.norm(moved) > 0.01  # the turntable carried the ball on
    np.testing.assert_allclose(env.sim.state()[:7], obs["agent_pos"][:7], atol=2e-3)
    frozen = gymnasium.make("dwamlib/TTBall-v0", obs_type="state").unwrapped
    frozen.reset(seed=1)
    assert frozen.advance(1.0)["time"] == 0.0


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="obs_type"):
        gymnasium.make("dwamlib/LineCar-v0", obs_type="rgb")
    env = gymnasium.make("dwamlib/LineCar-v0", obs_type="state").unwrapped
    with pytest.raises(ValueError, match="reset options"):
        env.reset(seed=0, options={"start": HOME_Q})
    env.reset(seed=0, options={"start_q": HOME_Q + 0.1})
    np.testing.assert_allclose(env.sim.state()[:7], HOME_Q + 0.1, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        env.step(HOME_Q)


def test_the_suite_scores_any_select_action_policy():
    """A reference policy behind the LeRobot-shaped interface, scored through gymnasium; the
    rows summarise like the evaluator's."""
    agent = LeRobotInterface(load_any_policy("data/references/oracle_state"))
    rows = score_suite(
        agent,
        "oracle",
        tasks=["line_cube"],
        trials=2,
        max_seconds=8.0,
        obs_type="state",
        progress=False,
    )
    assert [r["seed"] for r in rows] == [10000, 10001]
    s = summarise(rows)["oracle"]
    assert s["trials"] == 2 and s["sr"] == 100.0 and s["tasks"]["line_cube"]["successes"] == 2
    with pytest.raises(ValueError, match="unknown tasks"):
        score_suite(agent, tasks=["line_bus"], trials=1)
