"""The rollout evaluator: seeds, resumption, Wilson intervals, per-level blocks."""

import json

import numpy as np
import pytest

from dwamlib.eval import EVAL_SEED_OFFSET, EvalConfig, evaluate, success_table, summarise
from dwamlib.policy import Policy


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return Policy.untrained(seed=0).save(tmp_path_factory.mktemp("pol") / "policy")


def test_evaluate_resumes_and_summarises(folder, tmp_path):
    rows_file = tmp_path / "rows.jsonl"
    cfg = EvalConfig(max_seconds=1.0)
    rows = evaluate(
        {"a": folder}, ["line_cube", "tt_cube"], 2, cfg, out=rows_file, workers=1, progress=False
    )
    assert [(r["task"], r["seed"]) for r in rows] == [
        ("line_cube", EVAL_SEED_OFFSET),
        ("line_cube", EVAL_SEED_OFFSET + 1),
        ("tt_cube", EVAL_SEED_OFFSET),
        ("tt_cube", EVAL_SEED_OFFSET + 1),
    ]
    # a cut last line (an interrupted run) is dropped and that trial is run again
    lines = rows_file.read_text().splitlines()
    rows_file.write_text("\n".join(lines[:3]) + "\n" + lines[3][:20])
    again = evaluate(
        {"a": folder}, ["line_cube", "tt_cube"], 2, cfg, out=rows_file, workers=1, progress=False
    )
    assert [r["seed"] for r in again] == [r["seed"] for r in rows]
    assert [r["manipulation_score"] for r in again] == [r["manipulation_score"] for r in rows]
    s = summarise(again)["a"]
    assert s["trials"] == 4 and set(s["levels"]) == {"1", "2"}
    assert s["levels"]["1"]["trials"] == 2 and s["tasks"]["tt_cube"]["trials"] == 2
    assert sum(s["failures"].values()) == 4 - s["successes"]
    assert "a |" in success_table(summarise(again))


def test_summary_interval_and_rates():
    rows = [
        dict(
            name="x",
            task="line_cube",
            level=1,
            success=i < 3,
            manipulation_score=50.0,
            failure_reason=None if i < 3 else "timing_error",
        )
        for i in range(10)
    ]
    s = summarise(rows)["x"]
    assert s["sr"] == 30.0 and s["successes"] == 3 and s["failures"] == {"timing_error": 7}
    lo, hi = s["sr_ci95"]
    assert lo == pytest.approx(10.78, abs=0.01) and hi == pytest.approx(60.32, abs=0.01)
    json.dumps(s)


def test_bad_inputs_are_named(folder):
    with pytest.raises(ValueError, match="unknown task"):
        evaluate({"a": folder}, ["nope"], 1)
    with pytest.raises(FileNotFoundError, match="weights"):
        evaluate({"a": "/nonexistent"}, ["line_cube"], 1)
    with pytest.raises(ValueError, match="clock"):
        EvalConfig(clock="fast")


def test_diagnostics_run_and_noise_costs_precision(tmp_path):
    """Quick mode of the ambiguous-pair test and the noise sweep on an untrained policy."""
    from dwamlib.eval.diagnostics import along_track, noise_sensitivity
    from dwamlib.policy import Policy

    folder = Policy.untrained(seed=0).save(tmp_path / "policy")
    at = along_track(folder, ["line_cube"], pairs=2, times=(0.4, 0.8))
    assert set(at) == {"0.4", "0.8"}
    e = np.asarray(at["0.8"]["errors"])
    # the untrained policy stays near home: the pair's targets move in opposite directions
    # past the same gripper, so its along-track errors have opposite signs
    assert e.shape == (2, 2) and at["0.8"]["opposite"] == 1.0
    ns = noise_sensitivity(
        folder, (0.0, 0.05), ["line_cube"], 1, tmp_path / "noise.jsonl", workers=1, max_seconds=1.0
    )
    assert set(ns) == {"0.0", "0.05"} and all(b["trials"] == 1 for b in ns.values())


def test_open_loop_error_is_the_distance_to_the_demonstrated_chunks(tmp_path):
    """An untrained policy's chunks stay within ~0.02 rad of home (its action normalisation), so
    its open-loop error is, within that, the demonstrations' mean distance from home."""
    from dwamlib.dataset import BatchConfig, CollectConfig, DemoDataset, collect, make_batch
    from dwamlib.eval.diagnostics import open_loop_error
    from dwamlib.fr3 import HOME_Q

    collect(
        ["line_cube"],
        2,
        tmp_path / "d",
        cfg=CollectConfig(image_size=(64, 64)),
        workers=1,
        progress=False,
    )
    policy = Policy.untrained(seed=0)
    out = open_loop_error(policy, tmp_path / "d", "train", windows=8, seed=3)
    assert out["windows"] == 8 and out["split"] == "train"
    ds = DemoDataset(tmp_path / "d", "train")
    rng = np.random.default_rng([3, 11])
    eps = rng.integers(0, len(ds), 8)
    items = [(int(e), int(rng.integers(0, ds.lengths()[e]))) for e in eps]
    b = make_batch(ds, items, BatchConfig(chunk=16))
    far = np.abs(b["actions"][..., :7] - HOME_Q).mean(-1)[b["action_mask"]].mean()
    assert far > 0.1  # the demonstrations leave home: the test can tell
    assert abs(out["mae_rad"] - far) < 0.03
    # truth=True: a policy with an estimator reads the recorded target instead of its estimate

    import torch

    from dwamlib.model import ModelConfig
    from dwamlib.model.inputs import Normalizer

    with pytest.raises(ValueError, match="target estimator"):
        open_loop_error(policy, tmp_path / "d", "train", windows=2, truth=True)
    cfg = ModelConfig.tiny(variant="full", estimator="motion")
    token = Policy.untrained(cfg, seed=0, action_std=0.5)
    torch.nn.init.normal_(token.model.action.target_in.weight, std=3.0)
    token.meta["target_norm"] = Normalizer(np.zeros(6), np.full(6, 0.01)).to_dict()
    estimator = token.model.action.target_estimator
    own = open_loop_error(token, tmp_path / "d", "train", windows=8, seed=3)
    true = open_loop_error(token, tmp_path / "d", "train", windows=8, seed=3, truth=True)
    assert true["truth"] and not own["truth"]
    assert abs(true["mae_rad"] - own["mae_rad"]) > 1e-3  # the token moved the chunks
    assert token.model.action.target_estimator is estimator  # and the estimator is back


def test_grasp_timing_finds_a_policy_that_shuts_its_gripper_at_once(tmp_path):
    """A policy whose every command shuts the gripper closes in the first tick, as far from the
    target as the episode starts."""
    from dwamlib.eval.diagnostics import grasp_timing
    from dwamlib.fr3 import relative_target
    from dwamlib.model.inputs import Normalizer
    from dwamlib.policy import Policy
    from dwamlib.sim import make_env

    policy = Policy.untrained(seed=0)
    open_ = grasp_timing(policy, ["line_cube"], seeds=1, max_seconds=0.5)
    assert open_["closed"] == 0 and open_["median_close_s"] is None
    mean = policy.action_norm.mean.copy()
    mean[7] = 0.0
    policy.action_norm = Normalizer(mean, policy.action_norm.std)
    out = grasp_timing(policy, ["line_cube"], seeds=1, max_seconds=0.5)
    (t,) = out["trials"]
    env = make_env("line_cube", seed=t["seed"], cameras=())
    env.reset(t["seed"])
    rel = relative_target(env.privileged_state())
    start_cm, start_height_cm = 100 * np.linalg.norm(rel[:2]), 100 * rel[2]
    env.close()
    assert out["closed"] == 1 and t["close_s"] == pytest.approx(0.0)
    assert t["close_cm"] == pytest.approx(start_cm, abs=1.0) and not t["success"]
    # the hand starts far above the target: the target lies that far below the grip point
    assert start_height_cm < -10 and t["close_height_cm"] == pytest.approx(start_height_cm, abs=1.0)
    assert t["closest_cm"] <= t["close_cm"]
    assert t["approach_cm"] == {"0.80": None, "1.20": None, "1.60": None}  # past its 0.5 s


def test_the_experts_approach_closes_in_on_the_target():
    from dwamlib.eval.diagnostics import expert_approach

    out = expert_approach(["line_cube"], seeds=1)
    (t,) = out["trials"]
    d = [t["approach_cm"][k] for k in ("0.80", "1.20", "1.60")]
    assert d[0] > d[1] > d[2] and d[2] < 5.0  # within 5 cm 1.6 s in (it grasps at about 2 s)
    assert out["median_approach_cm"] == t["approach_cm"]
    # it closes once down: the target's centre within a centimetre below the grip point
    assert (
        -1.0 < t["close_height_cm"] < 0.0 and out["median_close_height_cm"] == t["close_height_cm"]
    )


def test_the_sign_test_gives_the_exact_binomial_tail():
    from math import comb

    from dwamlib.utils.stats import sign_test

    # 28 trials one policy won alone against 9 of the other: 2 P(X <= 9), X ~ Bin(37, 1/2)
    assert sign_test(28, 9) == pytest.approx(2 * sum(comb(37, i) for i in range(10)) / 2**37)
    assert sign_test(28, 9) == pytest.approx(0.002563, abs=1e-6)
    assert sign_test(9, 28) == sign_test(28, 9)  # two-sided
    assert sign_test(5, 5) == 1.0 and sign_test(0, 0) == 1.0  # capped; no discordant pair
    assert sign_test(6, 0) == pytest.approx(2 / 64)
    with pytest.raises(ValueError, match="discordant"):
        sign_test(-1, 3)


def test_paired_outcomes_count_only_the_pairs_both_ran():
    from dwamlib.utils.stats import paired_outcomes

    def rows(wins):
        return [{"task": "t", "seed": s, "success": w} for s, w in enumerate(wins)]

    a = rows([1, 1, 1, 0, 0, 1])
    b = rows([1, 0, 0, 1, 0])  # seed 5 not run by b
    out = paired_outcomes(a, b)
    assert (out["pairs"], out["a_only"], out["b_only"]) == (5, 2, 1)
    assert out["p"] == 1.0  # 2 P(X <= 1), X ~ Bin(3, 1/2) = 1


def test_the_diagnostics_run_on_a_recipe_folder_and_write_their_tables(tmp_path):
    """``experiment estimate|open_loop|grasp`` on a recipe folder's full policy: the true
    target with no noise is read back exactly, the open-loop rows cover both splits with and
    without the truth, the grasp rows set the policy beside the expert; reproduce leaves them
    out."""
    import json

    from dwamlib.dataset import CollectConfig, collect
    from dwamlib.eval.experiments import DIAGNOSTICS, EXPERIMENTS
    from dwamlib.eval.reproduce import run_experiment
    from dwamlib.model import ModelConfig
    from dwamlib.model.inputs import Normalizer

    runs = tmp_path / "runs"
    cfg = CollectConfig(hold_start=0.4)  # seeds 18 and 19 are a validation pair
    collect(["line_cube"], 4, runs / "demos", cfg=cfg, seed_offset=16, progress=False)
    (runs / "recipe.json").write_text("{}")
    policy = Policy.untrained(ModelConfig.tiny(variant="full", estimator="motion"), seed=0)
    policy.meta["target_norm"] = Normalizer(np.zeros(6), np.full(6, 0.1)).to_dict()
    policy.with_hold_start(0.4).save(runs / "full" / "policy")
    assert not set(DIAGNOSTICS) & set(EXPERIMENTS)
    kw = dict(trials=1, tasks=("line_cube",), workers=1, max_seconds=1.0)
    est = run_experiment("estimate", runs, tmp_path / "est", **kw)
    assert est["oracle"]["0.0"]["error_std"] == pytest.approx(0.0, abs=1e-6)
    assert set(est["oracle"]) == {"0.0", "0.25", "0.5", "1.0"}
    md = (tmp_path / "est" / "estimate.md").read_text()
    assert "truth + N(0, 0.5^2)" in md and "true position, estimated velocity" in md
    assert (tmp_path / "est" / "estimate.png").stat().st_size > 0
    ol = run_experiment("open_loop", runs, tmp_path / "ol", **kw)
    assert set(ol["rows"]) == {
        "train",
        "validation",
        "train (true target)",
        "validation (true target)",
    }
    assert all(r["windows"] == 8 and r["first_step"] == 8 for r in ol["rows"].values())
    gr = run_experiment("grasp", runs, tmp_path / "gr", **kw)
    assert gr["full"]["trials"][0]["task"] == "line_cube"
    assert gr["expert"]["median_approach_cm"]["0.80"] > 0
    assert json.loads((tmp_path / "gr" / "grasp.json").read_text())["policy"] == gr["policy"]
