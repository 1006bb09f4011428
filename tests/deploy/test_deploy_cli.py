"""``python -m dwamlib deploy`` and the execution ablation on a saved (untrained) policy."""

import json
import subprocess
import sys

import pytest

from dwamlib.eval import Protocol
from dwamlib.eval.experiments import execution


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, policy):
    return policy.save(tmp_path_factory.mktemp("ckpt") / "policy")


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "dwamlib", *args], capture_output=True, text=True, timeout=600
    )


def test_deploy_sim_clock_with_injected_latency(checkpoint, tmp_path):
    out = tmp_path / "summary.json"
    res = run(
        "deploy",
        "--checkpoint",
        str(checkpoint),
        "--task",
        "line_cube",
        "--seconds",
        "1",
        "--clock",
        "sim",
        "--latency",
        "0.12",
        "--execution",
        "sync",
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr[-2000:]
    s = json.loads(out.read_text())
    # 20 ticks: 0-2 wait for chunk 0, 3-18 run it, 19 waits for the next one
    assert s["ticks"] == 20 and s["idle_ticks"] == 4
    assert "idle_ticks" in res.stdout and "queue" in res.stderr


def test_deploy_names_a_missing_checkpoint(tmp_path):
    res = run("deploy", "--checkpoint", str(tmp_path / "nope"), "--task", "line_cube")
    assert res.returncode != 0 and "not a policy folder" in res.stderr


def test_execution_ablation_rows_and_summary(checkpoint, tmp_path):
    protocol = Protocol(
        tmp_path, tasks=("line_cube",), trials=1, latency=0.12, max_seconds=1.5, workers=1
    )
    res = execution.execution_ablation(checkpoint, protocol, progress=False)
    summ = res["execution"]
    assert list(summ) == [*execution.ROWS, "realcore+filter", "rtc+filter"]
    assert all(summ[m]["trials"] == 1 for m in summ)
    # the filtered rows changed commands the unfiltered ones sent as they were, and each row
    # carries its sign test against the row it changes
    assert summ["realcore"]["limited"] == 0 < summ["realcore+filter"]["limited"]
    assert summ["rtc+filter"]["vs"]["row"] == "rtc" and summ["rtc+filter"]["vs"]["pairs"] == 1
    assert summ["rtc_sg"]["vs"]["row"] == "rtc" and "vs" not in summ["sync"]
    assert summ["sync"]["idle_ticks"] > summ["realcore"]["idle_ticks"] == 3
    assert summ["sync"]["timing_offset_ms"] == pytest.approx(150.0)
    assert summ["rtc"]["timing_offset_ms"] == 0.0
    assert res["guided_cost"] > 1  # measured once, paid by both guided rows of the VJP
    assert summ["rtc_paper"]["guided_cost"] == res["guided_cost"]
    # the stop-gradient row measured and paid its own, smaller cost
    assert summ["rtc_sg"]["guided_cost"] == res["guided_cost_identity"] < res["guided_cost"]
    table = execution.table(summ)
    assert "RealCore + RTC (reference)" in table and "RealCore + RTC (paper)" in table
    assert "RealCore + RTC (stop-gradient)" in table
    assert "RealCore + RTC (reference) + command filter" in table and "rtc: " in table
    with pytest.raises(ValueError, match="filtered rows"):
        execution.execution_ablation(checkpoint, protocol, executions=("sync",))
