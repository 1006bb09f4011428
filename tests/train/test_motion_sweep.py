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


def test_lever_derive_gives_a_trained_policy_the_datas_motion_setting(demo_root, tmp_path):
    """``lever.py derive`` recomputes the flow under D8; ``train --keep-norm`` on it gives the
    policy stride 8 and the derived descriptor statistics, and keeps its state normalisation;
    under K8 it converts the policy's weights to 8 history intervals."""
    import subprocess
    import sys
    from pathlib import Path

    from dwamlib.dataset import DemoDataset

    lever = Path(__file__).resolve().parents[2] / "scripts" / "lever.py"
    init = Policy.untrained(seed=0).save(tmp_path / "init")

    def run(*args):
        res = subprocess.run(
            [sys.executable, str(lever), *args], capture_output=True, text=True, timeout=600
        )
        assert res.returncode == 0, res.stderr[-3000:]
        return res.stdout

    def train(data, out):  # two steps of L18's recipe on derived data, from ``init``
        return run(
            "train", "--data", str(data), "--init", str(init), "--out", str(out),
            "--stage", "3", "--steps", "2", "--batch", "2", "--keep-norm", "--fixed-windows",
            "--windows", "1", "--cache-dir", "", "--threads", "1",
        )  # fmt: skip

    d8 = tmp_path / "d8"
    run("derive", "--data", str(demo_root), "--setting", "D8", "--out", str(d8), "--workers", "1")
    base, derived = DemoDataset(demo_root, "train"), DemoDataset(d8, "train")
    assert (base.motion_cfg.policy_stride, derived.motion_cfg.policy_stride) == (4, 8)
    assert not np.allclose(base.descriptor_stats.mean, derived.descriptor_stats.mean)
    out = train(d8, tmp_path / "run")
    assert "Delta 8" in out
    trained, before = Policy.load(tmp_path / "run" / "policy"), Policy.load(init)
    assert trained.motion_cfg == derived.motion_cfg
    np.testing.assert_allclose(trained.descriptor_stats.mean, derived.descriptor_stats.mean)
    np.testing.assert_allclose(trained.state_norm.mean, before.state_norm.mean)
    # K8: another number of flow frames and kinematic tokens; the weights are converted
    k8 = tmp_path / "k8"
    run("derive", "--data", str(demo_root), "--setting", "K8", "--out", str(k8), "--workers", "1")
    out = train(k8, tmp_path / "run8")
    assert "K 4 -> 8" in out
    eight = Policy.load(tmp_path / "run8" / "policy")
    assert eight.cfg.history_count == eight.motion_cfg.history_count == 8
    assert eight.cfg.condition_latent_frames == 3
    assert eight.motion_cfg == DemoDataset(k8, "train").motion_cfg


def test_lever_table_sets_the_motion_sweep_beside_its_base(tmp_path):
    """``lever.py table --summary`` gives the sweep under L18's recipe its own block (L18 as the
    base setting) once a setting beside the base is measured, and not before."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    lever = Path(__file__).resolve().parents[2] / "scripts" / "lever.py"

    def row(policy, successes):
        block = {"successes": successes, "trials": 240, "sr": successes / 2.4,
                 "sr_ci95": [0.0, 100.0], "ms": 50.0}  # fmt: skip
        levels = {str(k): {**block, "successes": successes // 3, "trials": 80} for k in (1, 2, 3)}
        return {"policy": policy, "note": policy, **block, "levels": levels}

    log, summary = tmp_path / "log.jsonl", tmp_path / "summary.json"
    summary.write_text(json.dumps({"meta": {}}))

    def table(*rows):
        log.write_text("".join(json.dumps(r) + "\n" for r in rows))
        res = subprocess.run(
            [sys.executable, str(lever), "table", "--log", str(log), "--summary", str(summary),
             "--out", str(tmp_path / "levers.md")],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        return json.loads(summary.read_text())

    assert "sweep_recipe" not in table(row("L18_240", 131))
    sweep = table(row("L18_240", 131), row("sweep_D8_240", 100))["sweep_recipe"]
    assert {k: (v["row"], v["successes"]) for k, v in sweep.items()} == {
        "base": ("L18_240", 131),
        "D8": ("sweep_D8_240", 100),
    }
    md = (tmp_path / "sweep_recipe.md").read_text()
    assert "| setting |" in md and "| D8 | 41.7" in md
