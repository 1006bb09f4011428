"""``python -m dwamlib reproduce --quick``: the README's main command, end to end."""

import json
import subprocess
import sys

import pytest

from dwamlib.baselines import REFERENCES
from dwamlib.eval.artefacts import BUDGET_BYTES, verify
from dwamlib.eval.experiments.visual import LEVEL1

VARIANTS = ["static", "flow_only", "kinematic_only", "full"]


def test_reproduce_quick_writes_the_results_and_resumes(tmp_path):
    work, results = tmp_path / "work", tmp_path / "results"
    cmd = [
        sys.executable,
        "-m",
        "dwamlib",
        "reproduce",
        "--quick",
        "--work",
        str(work),
        "--results",
        str(results),
        "--workers",
        "2",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads((results / "summary.json").read_text())
    N = len(LEVEL1)  # quick mode: one trial on each level-1 task
    # the variants and the recipe's extension row (JSON keys are written sorted)
    assert sorted(s["ablation"]) == sorted([*VARIANTS, "full_past"])
    assert s["ablation_paired"]["full_past"]["pairs"] == N  # its sign test against full
    for v in [*VARIANTS, "full_past"]:
        b = s["ablation"][v]
        assert set(b) == {"successes", "trials", "sr", "sr_ci95", "ms"}
        assert b["trials"] == N and 0 <= b["successes"] <= N
        assert b["sr"] == 100 * b["successes"] / N
        lo, hi = b["sr_ci95"]
        assert 0 <= lo <= b["sr"] <= hi <= 100
    refs = s["references"]  # trained on the same demonstrations, the same protocol
    assert sorted(refs) == sorted(REFERENCES)
    assert all(b["trials"] == N for b in refs.values())
    rows = ["realcore", "realcore+filter", "rtc", "rtc+filter", "rtc_paper", "rtc_sg", "sync"]
    assert sorted(s["execution"]) == rows
    assert s["execution"]["rtc+filter"]["vs"]["row"] == "rtc"  # paired with what it changes
    assert s["execution"]["rtc"]["guided_cost"] > 1  # the guided rows paid for their VJP
    # the stop-gradient rows paid their own, smaller cost (no backward pass)
    assert s["execution"]["rtc_sg"]["guided_cost"] < s["execution"]["rtc"]["guided_cost"]
    assert s["execution"]["sync"]["timing_offset_ms"] > s["execution"]["rtc"]["timing_offset_ms"]
    assert set(s["latency_study"]) == {"static", "full"}
    vis = s["visual_shifts"]["full"]
    assert {"id", "background", "object_color", "lighting"} <= set(vis)
    assert vis["id"]["trials"] == 4  # the four level-1 tasks, one trial each
    shifts = ("background", "object_color", "lighting")
    assert vis["ood_ms"] == pytest.approx(sum(vis[k]["ms"] for k in shifts) / 3)
    assert s["reconstruction"]["steps"] == 10 and s["query_latency"]["total"]["mean_ms"] > 0
    # the rgb control reuses the ablation's flow_only trials (same seeds and protocol)
    assert s["rgb_control"]["flow_only"] == s["ablation"]["flow_only"]
    assert s["rgb_control"]["rgb_history"]["trials"] == N
    sweep = s["history_sweep"]
    assert sorted(sweep) == sorted(["base", "K2", "K8", "D2", "D8", "p95", "fixed"])
    assert (sweep["K8"]["K"], sweep["D2"]["Delta"], sweep["p95"]["scale"]) == (8, 2, "p95")
    assert sweep["fixed"]["scale"].startswith("fixed") and sweep["base"]["trials"] == 1
    # a longer stride or history leaves more of the early intervals before the episode's start
    assert sweep["D8"]["valid_intervals"] < sweep["base"]["valid_intervals"]
    assert sweep["K8"]["valid_intervals"] < sweep["base"]["valid_intervals"]
    for f in (
        "ablation.md",
        "references.md",
        "execution.md",
        "visual_shifts.md",
        "rgb_control.md",
        "sweep.md",
        "ablation.png",
        "latency.png",
        "sweep.png",
    ):
        assert (results / f).stat().st_size > 0
    manifest = json.loads((work / "data" / "manifest.json").read_text())
    assert manifest["total_bytes"] < BUDGET_BYTES and not verify(work / "data")
    assert "policies/full/weights.safetensors" in manifest["files"]
    card = (work / "data" / "policies" / "full" / "README.md").read_text()  # the model card
    full = s["ablation"]["full"]
    assert f"| **overall** | {full['trials']} | {full['sr']:.1f} [" in card
    # a second run finds every step done and rewrites the same numbers
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert again.returncode == 0, again.stderr[-3000:]
    s2 = json.loads((results / "summary.json").read_text())
    assert s2["ablation"] == s["ablation"] and s2["execution"] == s["execution"]
    assert s2["history_sweep"] == s["history_sweep"]
