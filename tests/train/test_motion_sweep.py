"""The motion-setting sweep (K, Delta, rendering scale) and the rgb_history control."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from dwamlib.motion import MotionConfig
from dwamlib.policy import Policy
from dwamlib.sim import make_env
from dwamlib.train.pipeline import (
    PipelineConfig,
    default_fixed_scale,
    run_motion_sweep,
    run_pipeline,
    sweep_settings,
)


@pytest.fixture(scope="module")
def pipeline_run(demo_root, text_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep_runs")
    cfg = replace(PipelineConfig.quick(), variants=("rgb_history",))
    run_pipeline(demo_root, out, cfg, progress=False)
    return out, cfg


def one_query(policy: Policy) -> tuple[np.ndarray, object]:
    env = make_env("line_cube", cameras=policy.cameras)
    obs, hist = env.reset(10_000), policy.new_history()
    for _ in range(12):
        hist.push(obs.images[policy.camera], obs.time)
        obs, _ = env.step(obs.state)
    hist.push(obs.images[policy.camera], obs.time)
    motion = hist.observation()
    torch.manual_seed(0)
    actions = policy(obs.images, obs.state, hist, obs.instruction)
    env.close()
    return actions, motion


def test_sweep_settings_cover_the_paper_grid():
    s = sweep_settings(MotionConfig(), 2.5)
    assert {n: (m.history_count, m.policy_stride) for n, m in s.items() if n[0] in "KDb"} == {
        "base": (4, 4),
        "K2": (2, 4),
        "K8": (8, 4),
        "D2": (4, 2),
        "D8": (4, 8),
    }
    assert s["p95"].percentile == 95.0 and s["base"].percentile == 99.0
    assert s["fixed"].render_scale == 2.5 and s["base"].render_scale is None


def test_rgb_history_control_trains_and_queries_with_past_frames(pipeline_run):
    out, _ = pipeline_run
    policy = Policy.load(out / "rgb_history_s3" / "policy")
    assert policy.cfg.history_kind == "rgb" and not policy.cfg.uses_kinematic_tokens
    actions, motion = one_query(policy)
    assert actions.shape == (16, 8) and np.isfinite(actions).all()
    # interval starts at step 12: 8, 4, 0 and -4 -> the oldest frame is black
    assert motion.past_rgb.shape[0] == 4 and not motion.past_rgb[0].any()
    assert motion.past_rgb[1:].reshape(3, -1).any(axis=1).all()


def test_motion_sweep_trains_one_policy_per_setting(pipeline_run, demo_root):
    out, cfg = pipeline_run
    base = MotionConfig()
    settings = {"K2": replace(base, history_count=2), "D8": replace(base, policy_stride=8)}
    policies = run_motion_sweep(demo_root, out, cfg, settings=settings, workers=1, progress=False)
    assert set(policies) == {"K2", "D8"}
    k2 = Policy.load(policies["K2"])
    assert k2.cfg.history_count == k2.motion_cfg.history_count == 2
    assert k2.cfg.condition_pad == 2
    actions, motion = one_query(k2)
    assert actions.shape == (16, 8) and np.isfinite(actions).all()
    np.testing.assert_array_equal(motion.intervals, [[4, 8], [8, 12]])
    d8 = Policy.load(policies["D8"])
    assert d8.motion_cfg.policy_stride == 8 and d8.cfg.history_count == 4
    # the settings were trained on their own history flow: the descriptor statistics differ
    assert not np.allclose(d8.descriptor_stats.mean, k2.descriptor_stats.mean)
    # resumable: nothing is retrained
    stamp = (out / "sweep" / "K2" / "full_s3" / "policy" / "meta.json").stat().st_mtime_ns
    run_motion_sweep(demo_root, out, cfg, settings=settings, workers=1, progress=False)
    assert (out / "sweep" / "K2" / "full_s3" / "policy" / "meta.json").stat().st_mtime_ns == stamp


def test_fixed_scale_is_the_mean_p99_displacement(demo_root):
    from dwamlib.dataset import DemoDataset

    stats = DemoDataset(demo_root).descriptor_stats
    assert default_fixed_scale(stats) == pytest.approx(stats.mean[3], abs=1e-3)


def test_sweep_needs_a_trained_video_expert(demo_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="distill"):
        run_motion_sweep(demo_root, tmp_path)
