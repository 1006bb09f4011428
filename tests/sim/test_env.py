"""The simulator: tasks, determinism, ambiguity, physics of the grasp, clocks, shifts, limits."""

import math

import numpy as np
import pytest

from dwamlib.sim import FAILURE_REASONS, TASKS, make_env
from dwamlib.sim.expert import ScriptedExpert
from dwamlib.sim.robot import DQ_MAX, HOME_Q, Q_MAX, Q_MIN
from dwamlib.sim.tasks import sample_params

HOLD = np.r_[HOME_Q, 1.0]


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_resets_and_steps(task):
    env = make_env(task, image_size=(32, 32))
    obs = env.reset(0)
    assert obs.images["head"].shape == (32, 32, 3) and obs.images["head"].dtype == np.uint8
    assert obs.state.shape == (8,) and obs.time == 0.0 and obs.instruction
    p0 = env.target_position()
    for _ in range(10):
        obs, info = env.step(HOLD)
    assert obs.time == pytest.approx(0.5)
    assert not info.done and not info.collided
    moved = np.linalg.norm(env.target_position()[:2] - p0[:2])
    assert moved > 0.005, f"{task}: the target did not move ({moved:.4f} m in 0.5 s)"
    assert abs(env.lift()) < 0.003  # still resting on its carrier
    assert TASKS[task].level in (1, 2, 3)


def test_tasks_are_the_papers_twelve():
    levels = {lvl: [t.title for t in TASKS.values() if t.level == lvl] for lvl in (1, 2, 3)}
    assert levels[1] == ["Line Car", "Line Tennis", "Line Cube", "Line Rat"]
    assert levels[2] == ["TT-Ball", "TT-Cube", "TT-Snack", "TT-Rat"]
    assert levels[3] == ["Complex Rat", "Complex Cube A", "Complex Cube B", "Complex Tennis"]
    for t in TASKS.values():
        assert len(t.instructions) >= 3 and len(t.held_out_instructions) >= 1
        assert not set(t.instructions) & set(t.held_out_instructions)


def test_seeds_are_deterministic():
    a, b = make_env("complex_cube_a"), make_env("complex_cube_a")
    oa, ob = a.reset(5), b.reset(5)
    np.testing.assert_array_equal(oa.images["head"], ob.images["head"])
    for _ in range(8):
        oa, _ = a.step(HOLD)
        ob, _ = b.step(HOLD)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(oa.images["side"], ob.images["side"])
    assert a.reset(6).instruction is not None
    assert not np.array_equal(a.reset(2).images["head"], a.reset(4).images["head"])


@pytest.mark.parametrize("task", ["line_cube", "tt_cube", "complex_cube_a", "complex_rat"])
def test_direction_ambiguous_pairs(task):
    """Seeds 2k and 2k + 1: the same first frame, opposite motion."""
    env = make_env(task, image_size=(64, 64))
    first, moves = [], []
    for seed in (6, 7):
        obs = env.reset(seed)
        first.append(obs.images["head"])
        p0 = env.target_position()
        for _ in range(10):
            env.step(HOLD)
        moves.append(env.target_position()[:2] - p0[:2])
    np.testing.assert_array_equal(first[0], first[1])
    cos = moves[0] @ moves[1] / (np.linalg.norm(moves[0]) * np.linalg.norm(moves[1]))
    assert cos < -0.9, f"{task}: the pair does not move in opposite directions (cos {cos:.2f})"


def test_expert_lifts_the_target_off_its_carrier():
    env = make_env("tt_snack", cameras=())
    expert = ScriptedExpert(env)
    for seed in (0, 1):
        env.reset(seed)
        expert.reset()
        while not env.done:
            _, info = env.step(expert.act())
        assert info.success and info.manipulation_score == 100.0
        assert env.lift() >= 0.03 and env.grasped()
        _, _, touches_other = env._touch
        assert not touches_other  # nothing but the fingers touches it


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds_on_a_few_seeds(task):
    env = make_env(task, cameras=())
    expert = ScriptedExpert(env)
    for seed in (10, 11):
        env.reset(seed)
        expert.reset()
        while not env.done:
            _, info = env.step(expert.act())
        assert info.success, f"{task} seed {seed}: {info.failure_reason}"


def test_realtime_clock_moves_the_world_during_advance():
    rt, sync = make_env("line_car", clock="realtime"), make_env("line_car", clock="frozen")
    for env in (rt, sync):
        env.reset(3)
        env.step(HOLD)
    p_rt, p_sync = rt.target_position(), sync.target_position()
    q_rt = rt.state()[:7].copy()
    rt.advance(0.4)
    sync.advance(0.4)
    assert np.linalg.norm(rt.target_position() - p_rt) > 0.008
    np.testing.assert_array_equal(sync.target_position(), p_sync)
    assert rt.time == pytest.approx(0.45) and sync.time == pytest.approx(0.05)
    np.testing.assert_allclose(rt.state()[:7], q_rt, atol=2e-3)  # the robot held its command


@pytest.mark.parametrize("shift", ["background", "object_color", "lighting"])
def test_visual_shifts_change_pixels_not_physics(shift):
    base, shifted = make_env("line_cube"), make_env("line_cube", visual_shift=shift)
    ob, os_ = base.reset(4), shifted.reset(4)
    changed = np.abs(ob.images["head"].astype(int) - os_.images["head"].astype(int)).max(-1) > 20
    assert changed.sum() >= 8  # the object colour shift changes only the target's pixels
    for _ in range(6):
        base.step(HOLD)
        shifted.step(HOLD)
    np.testing.assert_array_equal(base.data.qpos, shifted.data.qpos)


def test_randomised_scenes_change_per_seed_not_physics():
    """Domain randomisation: each episode's colours and lights come from its seed (the same
    seed, the same scene, on a reset and in a new environment), the physics never changes, and
    the evaluation's shifts lie inside the randomised ranges."""
    from dataclasses import fields

    from dwamlib.sim.scene import VISUAL_SHIFTS, random_style

    base, rnd = make_env("line_cube"), make_env("line_cube", visual_shift="randomised")
    heads = {s: rnd.reset(s).images["head"].astype(int) for s in (4, 5)}
    again = make_env("line_cube", visual_shift="randomised").reset(4).images["head"]
    np.testing.assert_array_equal(heads[4], again)  # a scene is its seed's
    assert (np.abs(heads[4] - heads[5]).max(-1) > 20).mean() > 0.3  # seeds differ widely
    rnd.reset(4)
    base.reset(4)
    for _ in range(6):
        base.step(HOLD)
        rnd.step(HOLD)
    np.testing.assert_array_equal(base.data.qpos, rnd.data.qpos)
    # the ranges of random_style cover every evaluation shift, field by field
    styles = [random_style(np.random.default_rng(i)) for i in range(400)]
    for shift, style in VISUAL_SHIFTS.items():
        for f in fields(style):
            if f.name == "target_rgba":
                continue
            got = np.array([getattr(s, f.name) for s in styles])
            v = np.asarray(getattr(style, f.name))
            assert (got.min(0) - 0.02 <= v).all() and (v <= got.max(0) + 0.02).all(), (shift, f)


def test_commands_are_clipped_to_the_limits():
    env = make_env("tt_cube", cameras=())
    env.reset(0)
    far = np.r_[Q_MAX + 1.0, 1.0]
    _, info = env.step(far)
    assert info.clipped_position == 7 and info.clipped_velocity >= 1
    cmd = env._command
    assert (np.abs(cmd - HOME_Q) <= DQ_MAX * 0.05 + 1e-9).all()
    for _ in range(80):
        _, info = env.step(far)
        if info.done:
            break
    assert (env._command <= Q_MAX + 1e-9).all() and (env._command >= Q_MIN - 1e-9).all()
    assert (env.state()[:7] <= Q_MAX + 0.02).all()


@pytest.mark.parametrize(
    "bad", [np.zeros(7), np.zeros((2, 8)), np.r_[HOME_Q, np.nan], np.r_[HOME_Q[:6], np.inf, 1.0]]
)
def test_bad_actions_raise(bad):
    env = make_env("tt_cube", cameras=())
    env.reset(0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown task"):
        make_env("juggle")
    with pytest.raises(ValueError, match="clock"):
        make_env("tt_cube", clock="slow")
    with pytest.raises(ValueError, match="visual_shift"):
        make_env("tt_cube", visual_shift="fog")
    with pytest.raises(ValueError, match="camera"):
        make_env("tt_cube", cameras=("top",))
    with pytest.raises(ValueError, match="seed"):
        sample_params(TASKS["tt_cube"], -1)
    env = make_env("tt_cube")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(HOLD)


def test_a_policy_that_does_nothing_fails_with_a_reason():
    env = make_env("line_car", cameras=())
    env.reset(1)
    while not env.done:
        _, info = env.step(HOLD)
    assert not info.success and info.failure_reason in FAILURE_REASONS
    assert info.failure_reason == "tracking_loss"  # the car drove out of the workspace
    assert 0.0 <= info.manipulation_score <= 50.0  # halved for leaving the workspace


def test_closing_in_the_wrong_place_is_a_timing_or_spatial_error():
    env = make_env("tt_cube", cameras=())
    env.reset(2)
    env.step(np.r_[HOME_Q, 0.0])  # close at once, far above the target
    while not env.done:
        _, info = env.step(np.r_[HOME_Q, 0.0])
    assert info.failure_reason in ("timing_error", "spatial_misalignment")
    assert env.time == pytest.approx(30.0, abs=0.06)


def test_domino_motion_is_usable_by_any_task():
    env = make_env("tt_cube", trajectory="domino-3", cameras=())
    env.reset(0)
    p0 = env.target_position()
    for _ in range(10):
        env.step(HOLD)
    assert np.linalg.norm(env.target_position() - p0) > 1e-3
    with pytest.raises(ValueError, match="trajectory"):
        make_env("tt_cube", trajectory="domino-4").reset(0)


def test_prediction_matches_the_future():
    env = make_env("complex_cube_a", cameras=())
    env.reset(8)
    env.step(HOLD)
    predicted, _ = env.predict_target(0.5)
    for _ in range(10):
        env.step(HOLD)
    assert np.linalg.norm(env.target_position() - predicted) < 0.003
    assert math.isfinite(env.target_yaw())
