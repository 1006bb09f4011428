"""The competent recipe: typed data in a registry, its quick size end to end through the real
command (and a second run that redoes nothing), and the paper's channels as the only way motion
reaches a variant's actions."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from dwamlib.model.dynamicwam import kinematic_input
from dwamlib.motion import MotionConfig
from dwamlib.motion.synthetic import translating_object
from dwamlib.policy import InferenceConfig, Policy
from dwamlib.recipe import (
    RECIPES,
    DemoRecipe,
    EstimatorRecipe,
    Recipe,
    SelectionRecipe,
    get_recipe,
    model_config,
)


def test_the_registry_names_its_recipes_and_refuses_others():
    assert sorted(RECIPES) == ["competent"]
    r = get_recipe("competent")
    assert r.variants[0] == "full" and r.base == "shipped" and r.demos.hold_start == 0.4
    q = get_recipe("competent", quick=True)
    assert q.name == "competent-quick" and q.stage3.steps < r.stage3.steps
    with pytest.raises(ValueError, match="unknown recipe 'competant'.*competent"):
        get_recipe("competant")


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: DemoRecipe(episodes=0), "DemoRecipe.episodes"),
        (lambda: DemoRecipe(hold_start=-1.0), "DemoRecipe.hold_start"),
        (lambda: EstimatorRecipe(rounds=-1), "EstimatorRecipe.rounds"),
        (lambda: EstimatorRecipe(fit_steps=0), "EstimatorRecipe.fit_steps"),
        (lambda: SelectionRecipe(noise_scales=()), "SelectionRecipe.noise_scales"),
        (lambda: SelectionRecipe(noise_scales=(1.5,)), "SelectionRecipe.noise_scales"),
        (lambda: Recipe.competent(base="hub"), "Recipe.base"),
        (lambda: Recipe.competent(variants=("fill",)), "Recipe.variants"),
        (lambda: Recipe.competent(teacher_noise=-0.1), "Recipe.teacher_noise"),
    ],
)
def test_impossible_recipe_values_are_refused_by_name(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_each_variant_reads_its_own_motion_channels_and_nothing_else():
    r = Recipe.competent()
    channels = {
        v: (model_config(r, v, 4).estimator_history, model_config(r, v, 4).estimator_kinematics)
        for v in ("full", "flow_only", "kinematic_only", "static", "rgb_history")
    }
    assert channels == {
        "full": ("flow", 4 * 14),  # the renderings and the descriptors
        "flow_only": ("flow", 0),
        "kinematic_only": ("none", 4 * 14),
        "static": ("none", 0),  # no motion input at all
        "rgb_history": ("rgb", 0),  # the control's channel is the raw past frames
    }
    assert all(model_config(r, v, 4).estimator == "motion" for v in channels)
    # the past-frame extension reads raw past head frames, the renderings' place
    past = replace(model_config(r, "full", 4), estimator="past")
    assert (past.estimator_history, past.estimator_kinematics) == ("rgb", 0)


def test_the_kinematic_input_masks_as_the_kinematic_tokens_do():
    f = torch.arange(2 * 12, dtype=torch.float32).reshape(1, 2, 12) + 1.0
    iv = torch.tensor([[True, False]])
    av = torch.tensor([[False, True]])  # the first has no predecessor; the second is invalid
    out = kinematic_input(f, iv, av).reshape(2, 14)
    assert torch.equal(out[0, :9], f[0, 0, :9]) and torch.all(out[0, 9:12] == 0)
    assert torch.all(out[1, :12] == 0)  # an invalid interval reads as zeros
    assert out[0, 12:].tolist() == [1.0, 0.0] and out[1, 12:].tolist() == [0.0, 0.0]


def _live_policy(**changes) -> Policy:
    """An untrained full policy of the recipe's layout whose estimator and token are live (the
    estimator's last layer and the token's input drawn, not zero), so that every input it
    reads moves the chunk."""
    cfg = replace(model_config(Recipe.competent(), "full", 4), **changes)
    policy = Policy.untrained(cfg, seed=0)
    g = torch.Generator().manual_seed(1)
    est = policy.model.action.target_estimator
    for p in (*est.pixel_mlp[-1].parameters(), *policy.model.action.target_in.parameters()):
        p.data = torch.randn(p.shape, generator=g)
    return policy


def _observation(policy):
    """Frames of a textured scene moving 1.5 px per frame through the policy's own history."""
    pos = np.stack([10 + 1.5 * np.arange(24), 20 + 0.5 * np.arange(24)], axis=1)
    seq = translating_object(pos, seed=3)
    history = policy.new_history()
    for frame, t in zip(seq.frames, seq.timestamps, strict=True):
        history.push(frame, float(t))
    return seq.frames[-1], history.observation()


def _chunk(policy, frame, obs):
    state = np.concatenate([np.zeros(7), [1.0]])
    state[3], state[5] = -2.0, 1.5  # inside the FR3's limits
    g = torch.Generator().manual_seed(0)
    return policy.query({"head": frame}, state, obs, "pick up the cube", generator=g)


def test_full_acts_on_past_frames_only_through_the_renderings_and_descriptors():
    policy = _live_policy()
    frame, obs = _observation(policy)
    assert obs.past_rgb is None  # the policy's history does not even keep the raw frames
    chunk = _chunk(policy, frame, obs)
    rng = np.random.default_rng(0)
    other_past = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    same = _chunk(policy, frame, replace(obs, past_rgb=other_past))
    np.testing.assert_array_equal(same, chunk)  # other raw past frames: the same chunk
    # ... while each of the paper's channels does move it (so the comparison can fail)
    flow = _chunk(policy, frame, replace(obs, flow_rgb=obs.flow_rgb[:, :, ::-1].copy()))
    kin = _chunk(policy, frame, replace(obs, features=obs.features * 2.0))
    assert np.abs(flow - chunk).max() > 1e-4 and np.abs(kin - chunk).max() > 1e-4


def test_the_past_frame_extension_does_read_the_raw_frames():
    policy = _live_policy(estimator="past")
    frame, obs = _observation(policy)
    assert obs.past_rgb is not None
    chunk = _chunk(policy, frame, obs)
    moved = _chunk(policy, frame, replace(obs, past_rgb=obs.past_rgb[:, ::-1].copy()))
    assert not np.array_equal(moved, chunk)  # the same query is bit-exact: any change is real


def test_inference_settings_travel_with_the_weights(tmp_path):
    policy = Policy.untrained()
    settings = InferenceConfig(hold_start=0.4, action_noise_scale=0.5, sampling_steps=12)
    policy.with_inference(settings).save(tmp_path / "p")
    loaded = Policy.load(tmp_path / "p")
    assert loaded.inference == settings
    assert loaded.hold_start == 0.4 and loaded.sampler.action_noise_scale == 0.5
    with pytest.raises(TypeError, match="InferenceConfig"):
        policy.with_inference({"hold_start": 0.4})
    with pytest.raises(ValueError, match="sampling_steps|cached_video_steps"):
        policy.with_inference(InferenceConfig(sampling_steps=1))


def _recipe_cmd(out, *extra):
    return [
        sys.executable, "-m", "dwamlib", "train", "--recipe", "competent", "--quick",
        "--out", str(out), "--variants", "full,static", *extra,
    ]  # fmt: skip


def test_the_quick_recipe_builds_every_step_and_a_second_run_redoes_none(tmp_path):
    out = tmp_path / "recipe"
    res = subprocess.run(_recipe_cmd(out), capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    steps = [e["step"] for e in log]
    per_variant = ["latents", "stage2", "stage3", "estimator", "select"]
    assert steps == ["demos", "vae", "teacher", "distill"] + [
        f"{v}/{s}" for v in ("full", "static") for s in per_variant
    ] + [f"full_past/{s}" for s in ("stage3", "estimator", "select")]
    assert all(e["seconds"] >= 0 for e in log)
    for v in ("full", "static"):
        policy = Policy.load(out / v / "policy")
        sel = json.loads((out / v / "select" / "done.json").read_text())["result"]
        assert policy.inference == InferenceConfig(**sel["chosen"])  # acts as it was chosen
        assert policy.hold_start == 0.4 and sel["seeds"][0] == 11_000  # validation seeds
        assert policy.cfg.estimator == "motion" and policy.cfg.variant == v
        est = json.loads((out / v / "estimator" / "done.json").read_text())["result"]
        assert est["rounds"][0]["rollouts"]["seeds"] == 20_000
    # the estimator was fitted: its weights moved from the Stage-3 policy's
    s3 = Policy.load(out / "full" / "stage3" / "policy").model.action.target_estimator
    fin = Policy.load(out / "full" / "policy").model.action.target_estimator
    assert not torch.equal(s3.pixel_mlp[-1].weight, fin.pixel_mlp[-1].weight)
    # the extension: full's experts as trained, its own estimator of the raw past frames
    past = Policy.load(out / "full_past" / "policy")
    assert past.cfg.estimator == "past" and past.cfg.variant == "full"
    assert past.meta["stage3_of"] == "full" and past.inference.hold_start == 0.4
    full3 = Policy.load(out / "full" / "stage3" / "policy").model.state_dict()
    for k, v in Policy.load(out / "full_past" / "stage3" / "policy").model.state_dict().items():
        if not k.startswith("action.target_estimator."):
            assert torch.equal(v, full3[k]), k
    stamp = (out / "full" / "stage3" / "policy" / "weights.safetensors").stat().st_mtime_ns
    again = subprocess.run(_recipe_cmd(out), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    assert len((out / "log.jsonl").read_text().splitlines()) == len(log)  # nothing redone
    assert "skipped" in again.stdout
    assert (out / "full" / "stage3" / "policy" / "weights.safetensors").stat().st_mtime_ns == stamp
    # another recipe into the same folder is refused by name, before any work
    other = subprocess.run(
        _recipe_cmd(out, "--base", "train"), capture_output=True, text=True, timeout=300
    )
    assert other.returncode != 0 and "another recipe" in other.stderr


def test_motion_config_is_the_recipes_default():
    # the recipe records its demonstrations with the paper's motion setting (K 4, Delta 4)
    m = MotionConfig()
    assert (m.history_count, m.policy_stride) == (4, 4)
