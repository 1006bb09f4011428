"""The real commands, run with tiny sizes."""

import json
import subprocess
import sys

import numpy as np


def run(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "dwamlib", *args],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
        **kw,
    )


def test_demo_writes_its_figure_and_summary(tmp_path):
    out = tmp_path / "demo"
    res = run("demo", "--out", str(out))
    assert (out / "flow_history_two_speeds.png").stat().st_size > 10_000
    summary = json.loads((out / "demo_summary.json").read_text())
    assert summary["max_rendering_difference_scaled_field"] <= 1
    np.testing.assert_allclose(summary["speed_ratio"], 2.0, rtol=0.1)
    assert "speed ratio" in res.stdout


def test_bench_motion_prints_its_numbers():
    res = run("bench", "motion", "--quick", "--size", "64")
    assert "ms / query" in res.stdout and "frames/s" in res.stdout


def test_unknown_command_fails_clearly():
    res = subprocess.run([sys.executable, "-m", "dwamlib", "fly"], capture_output=True, text=True)
    assert res.returncode == 2 and "invalid choice" in res.stderr


def test_collect_command_is_resumable(tmp_path):
    out = tmp_path / "demos"
    args = (
        "collect",
        "--tasks",
        "tt_cube,line_car",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--workers",
        "2",
        "--image-size",
        "32",
    )
    res = run(*args)
    assert "4 episodes" in res.stdout and "4 new" in res.stdout
    res = run(*args)
    assert "0 new, 4 already there" in res.stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert {e["task"] for e in manifest["episodes"]} == {"tt_cube", "line_car"}


def test_bench_sim_quick_prints_the_table():
    res = run("bench", "sim", "--quick")
    assert "real time" in res.stdout and "| line_car | 1 |" in res.stdout


def test_view_command_serves_and_stops():
    res = run("view", "--task", "tt_ball", "--port", "0", "--seconds", "2")
    assert "viewer at http://127.0.0.1:" in res.stdout


def test_bench_latency_quick_prints_the_breakdown():
    res = run("bench", "latency", "--quick")
    for part in (
        "motion",
        "VAE encoding",
        "text",
        "denoising, cached",
        "uncached / cached",
        "guided",
    ):
        assert part in res.stdout


def test_bench_deploy_quick_prints_ratios_against_realcore():
    res = run("bench", "deploy", "--quick")
    assert res.returncode == 0, res.stderr[-2000:]
    out = res.stdout
    assert "guided / unguided query cost" in out and "switch gap" in out
    rows = {
        ln.split()[0]: ln.split() for ln in out.splitlines() if ln.strip()[:3] in ("rea", "rtc")
    }
    assert set(rows) >= {"realcore", "rtc", "rtc_paper", "rtc_sg"}
    assert "stop-gradient guidance (rtc_sg)" in out
    assert float(rows["realcore"][2]) == 1.0  # the ratios are against RealCore
    assert "inside the" in out and "median ratio" in out


def test_train_pipeline_quick_runs_every_stage_and_resumes(tmp_path):
    data = tmp_path / "demos"
    run("collect", "--tasks", "tt_cube", "--episodes", "2", "--out", str(data), "--workers", "1")
    out = tmp_path / "runs"
    res = run("train", "--pipeline", "--quick", "--data", str(data), "--out", str(out))
    for variant in ("static", "flow_only", "kinematic_only", "full"):
        assert (out / f"{variant}_s3" / "policy" / "weights.safetensors").exists()
        assert variant in res.stdout
    recon = json.loads((out / "distill" / "reconstruction.json").read_text())
    assert recon["steps"] == 10 and recon["psnr_db"] > 0
    stamp = (out / "full_s3" / "policy" / "weights.safetensors").stat().st_mtime_ns
    run("train", "--pipeline", "--quick", "--data", str(data), "--out", str(out))  # all done
    assert (out / "full_s3" / "policy" / "weights.safetensors").stat().st_mtime_ns == stamp
    from dwamlib.policy import Policy

    policy = Policy.load(out / "full_s3" / "policy")
    assert policy.cfg.variant == "full" and policy.meta["stage"] == 3
    # the shipped float16 copies: within budget, verifiable, and they act like the originals
    import numpy as np
    import torch

    from dwamlib.eval.artefacts import BUDGET_BYTES, ship, verify
    from dwamlib.motion import MotionHistory

    manifest = ship(out, tmp_path / "data", "test")
    assert manifest["total_bytes"] < BUDGET_BYTES and not verify(tmp_path / "data")
    small = Policy.load(tmp_path / "data" / "policies" / "full")
    hist, frame = MotionHistory(), np.full((64, 64, 3), 90, np.uint8)
    for t in range(6):
        hist.push(frame, 0.05 * t)
    a, b = (
        p({"head": frame}, np.zeros(8), hist, "pick up the cube", generator=torch.Generator())
        for p in (policy, small)
    )
    assert np.abs(a - b).max() < 1e-2 * (np.abs(a).max() + 1)
    (tmp_path / "data" / "vae" / "weights.safetensors").write_bytes(b"broken")
    assert verify(tmp_path / "data") == ["vae/weights.safetensors"]
    # with the results, every shipped policy gets a model card stating its numbers
    block = {"successes": 3, "trials": 4, "sr": 75.0, "sr_ci95": [30.06, 95.44], "ms": 80.0}
    summary = {
        "ablation": {"full": block},
        "ablation_levels": {"full": {"2": block}},
        "meta": {"date": "2026-12-25", "config": {"ablation_trials": 4, "tasks": ["tt_cube"]}},
    }
    ship(out, tmp_path / "carded", "test", summary=summary, recipe={"name": "test"})
    card = (tmp_path / "carded" / "policies" / "full" / "README.md").read_text()
    assert "| **overall** | 4 | 75.0 [30.1, 95.4] | 80.0 |" in card
    assert (
        "## Measured" not in (tmp_path / "carded" / "policies" / "static" / "README.md").read_text()
    )
    assert Policy.from_pretrained(tmp_path / "carded" / "policies" / "full").cfg.variant == "full"
    assert not verify(tmp_path / "carded")


def test_bench_gpu_checks_its_path_on_the_cpu_and_says_when_there_is_no_gpu(tmp_path):
    out = tmp_path / "gpu.json"
    res = run("bench", "gpu", "--device", "cpu", "--quick", "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(out.read_text())
    q = got["query_bf16"]
    assert got["device"] == "cpu" and got["config"].startswith("tiny")
    assert q["uncached_ms"] > q["cached_ms"] > 0 and q["peak_memory_gib"] > 0
    assert got["stage3_tiny"]["steps_per_s"] > 0 and got["stage3_tiny"]["batch"] == 16
    import torch

    if not torch.cuda.is_available():
        none = tmp_path / "none.json"
        res = run("bench", "gpu", "--out", str(none))
        assert res.returncode == 0 and "no GPU on this machine" in res.stdout
        assert not none.exists()


def test_bench_train_quick_prints_every_stage(tmp_path):
    """Every stage is timed, in a scratch folder that is gone afterwards."""
    import os

    res = run("bench", "train", "--quick", env={**os.environ, "TMPDIR": str(tmp_path)})
    assert not list(tmp_path.glob("dwam_*")), list(tmp_path.iterdir())
    for stage in ("vae", "teacher", "distill", "stage2", "stage3", "stage3_warm_cache"):
        assert f"| {stage} |" in res.stdout
    assert "Stage 3 on fixed windows:" in res.stdout and "while encoding" in res.stdout
