"""The reference policies train and act on a tiny dataset, through the project's evaluator."""

import json

import numpy as np
import pytest
import torch

from dwamlib.baselines import REFERENCES, ReferencePolicy, train_reference
from dwamlib.baselines.data import load_steps
from dwamlib.baselines.train import fixed_window_steps
from dwamlib.dataset import CollectConfig, DemoDataset, collect
from dwamlib.dataset.dataset import WindowSampler
from dwamlib.eval import EvalConfig, evaluate
from dwamlib.eval.diagnostics import open_loop_items, reference_open_loop_error
from dwamlib.fr3 import PRIVILEGED_FIELDS, relative_target
from dwamlib.sim import make_env
from dwamlib.sim.tasks import task_of_instruction
from dwamlib.train.trainer import TrainConfig


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref_demos")
    collect(["line_cube", "tt_cube"], 2, root, cfg=CollectConfig(), workers=1, progress=False)
    return root


def test_demonstrations_record_the_privileged_state_the_env_serves(demos):
    steps = load_steps(demos)
    assert steps.privileged.shape == (len(steps), len(PRIVILEGED_FIELDS))
    env = make_env("line_cube", seed=0, cameras=())
    env.reset(0)
    p = env.privileged_state()
    np.testing.assert_allclose(p[:3], env.target_position(), atol=1e-6)
    assert p[7] ** 2 + p[6] ** 2 == pytest.approx(1.0, abs=1e-5)  # (sin, cos) of the yaw
    # the layout PRIVILEGED_FIELDS names, as the auxiliary head and the probes read it
    rel = relative_target(p)
    np.testing.assert_allclose(rel[:3], env.target_position() - env.ee_position(), atol=1e-6)
    np.testing.assert_allclose(rel[3:], env.target_velocity(), atol=1e-6)
    env.close()
    # the first recorded step of line_cube seed 0 is the reset state
    first = load_steps(demos).privileged[0]
    np.testing.assert_allclose(first[:3], p[:3], atol=1e-5)


@pytest.mark.parametrize("name", list(REFERENCES))
def test_reference_loss_falls_and_it_acts(demos, tmp_path, name):
    cfg = TrainConfig(steps=40, batch_size=32, lr=2e-3, warmup=2, log_every=5, ckpt_every=40)
    cfg.progress = False
    policy = train_reference(name, demos, tmp_path / name, cfg)
    hist = json.loads((tmp_path / name / "history.json").read_text())
    assert hist[-1]["loss"] < 0.7 * hist[0]["loss"]
    assert isinstance(ReferencePolicy.load(tmp_path / name / "policy"), ReferencePolicy)
    rows = evaluate(
        {name: tmp_path / name / "policy"},
        ["line_cube"],
        1,
        EvalConfig(max_seconds=1.0),
        workers=1,
        progress=False,
    )
    assert rows[0]["queries"] >= 2 and rows[0]["name"] == name
    assert policy.needs_privileged == (REFERENCES[name].inputs == "state")


def test_the_motion_blind_reference_cannot_see_velocity():
    blind = REFERENCES["oracle_state_no_velocity"].privileged
    assert "target_vx" not in blind and "carrier_yaw_rate" not in blind
    assert "target_x" in blind and set(blind) < set(REFERENCES["oracle_state"].privileged)


def test_the_token_reference_reads_what_the_target_token_carries():
    """oracle_token: the target's position (with the grip point) and velocity, no yaw, no yaw
    rate: the fields ESTIMATE_FIELDS are made of (fr3.relative_target)."""
    fields = REFERENCES["oracle_token"].privileged
    p = np.arange(len(PRIVILEGED_FIELDS), dtype=np.float32) + 1.0
    rel = relative_target(p)
    idx = [PRIVILEGED_FIELDS.index(f) for f in fields]
    # every value of the token is a difference or a copy of the fields the reference reads
    for v in rel:
        assert any(v == p[i] for i in idx) or any(v == p[i] - p[j] for i in idx for j in idx)
    assert not {"target_yaw_sin", "target_yaw_cos", "carrier_yaw_rate"} & set(fields)
    assert {"target_vx", "target_vy", "target_vz"} <= set(fields)


def test_a_state_reference_refuses_to_run_without_the_privileged_state(demos, tmp_path):
    cfg = TrainConfig(steps=2, batch_size=8, warmup=1, ckpt_every=2)
    cfg.progress = False
    policy = train_reference("oracle_state", demos, tmp_path / "o", cfg)
    with pytest.raises(ValueError, match="privileged target state"):
        policy.query({}, np.zeros(8), None, "grasp the moving cube")
    assert task_of_instruction("grasp the moving cube") == "line_cube"
    with pytest.raises(ValueError, match="not an instruction"):
        task_of_instruction("make coffee")


def test_the_latency_study_runs_a_reference_synchronously_alone(demos, tmp_path):
    from dwamlib.eval import Protocol
    from dwamlib.eval.experiments import latency

    cfg = TrainConfig(steps=10, batch_size=32, lr=2e-3, warmup=2, log_every=5, ckpt_every=10)
    cfg.progress = False
    train_reference("oracle_state", demos, tmp_path / "ref", cfg)
    protocol = Protocol(tmp_path / "lat", tasks=("line_cube",), trials=1, workers=1)
    protocol = protocol.with_(max_seconds=1.0, latencies=(0.0, 0.2))
    folder = {"ref": tmp_path / "ref" / "policy"}
    res = latency.run(protocol, folder, {"ref": ("sync",)})
    assert set(res["ref"]) == {"sync"} and set(res["ref"]["sync"]) == {"0.0", "0.2"}
    assert all(b["trials"] == 1 for b in res["ref"]["sync"].values())
    assert not list((tmp_path / "lat").glob("*guided_cost*"))  # no RTC: nothing to measure
    assert latency.run(protocol, folder) == res  # a reference's default: synchronous alone
    with pytest.raises(ValueError, match="unknown executions"):
        latency.run(protocol, folder, {"ref": ("realcore",)})


def test_fixed_windows_are_the_ones_a_fixed_window_policy_sees(demos):
    steps = load_steps(demos)
    ds = DemoDataset(demos, "train")
    starts = np.flatnonzero(steps.step == 0)
    np.testing.assert_array_equal(np.diff(np.append(starts, len(steps))), ds.lengths())
    pool = fixed_window_steps(steps, 3, seed=5)
    items = WindowSampler(ds.lengths(), 3, seed=5, resample=False).epoch_items(0)
    assert sorted(starts[e] + s for e, s in items) == pool.tolist()
    assert len(set(pool.tolist())) == 3 * len(ds)  # three distinct steps of every episode
    episode = np.searchsorted(starts, pool, side="right") - 1
    assert (np.bincount(episode, minlength=len(ds)) == 3).all()
    with pytest.raises(ValueError, match="windows_per_episode"):
        fixed_window_steps(steps, 0)


def test_a_reference_on_fixed_windows_trains_on_them_alone(demos, tmp_path):
    cfg = TrainConfig(steps=30, batch_size=32, lr=2e-3, warmup=2, log_every=5, ckpt_every=30)
    cfg.progress = False
    policy = train_reference("oracle_token", demos, tmp_path / "w", cfg, windows_per_episode=2)
    assert policy.meta["train"]["samples"] == 2 * len(DemoDataset(demos, "train"))
    assert policy.meta["train"]["windows_per_episode"] == 2
    hist = json.loads((tmp_path / "w" / "history.json").read_text())
    assert hist[-1]["loss"] < 0.7 * hist[0]["loss"]


def test_reference_open_loop_error_is_the_mean_joint_error_on_the_shared_windows(demos, tmp_path):
    cfg = TrainConfig(steps=4, batch_size=8, lr=1e-3, warmup=1, ckpt_every=4)
    cfg.progress = False
    policy = train_reference("oracle_state", demos, tmp_path / "r", cfg)
    # a regressor that always answers the normalised zero: the mean command of the data
    policy.net.forward = lambda vec, frames=None: torch.zeros(len(vec), 16, 8)
    rep = reference_open_loop_error(policy, demos, "train", windows=40, seed=3)
    steps = load_steps(demos)
    starts = np.flatnonzero(steps.step == 0)
    items = open_loop_items(DemoDataset(demos, "train").lengths(), 40, 3)
    idx = np.array([starts[e] + s for e, s in items])
    true, mask = steps.chunks(idx, 16)
    err = np.abs(true[..., :7] - policy.action_norm.mean[:7]).mean(-1)
    assert rep["windows"] == 40
    assert rep["mae_rad"] == pytest.approx(err[mask].mean(), rel=1e-5)
    assert rep["mae_first4_rad"] == pytest.approx(err[:, :4][mask[:, :4]].mean(), rel=1e-5)
    # the draws of the results measured before first_step existed, and the ones past a hold
    lengths = DemoDataset(demos, "train").lengths()
    rng = np.random.default_rng([3, 11])
    old = [(int(e), int(rng.integers(0, lengths[e]))) for e in rng.integers(0, len(lengths), 40)]
    assert items == old
    late = open_loop_items(lengths, 40, 3, first_step=8)
    assert [e for e, _ in late] == [e for e, _ in items] and min(s for _, s in late) >= 8
    rep8 = reference_open_loop_error(policy, demos, "train", windows=40, seed=3, first_step=8)
    assert rep8["first_step"] == 8 and rep8["mae_rad"] != rep["mae_rad"]


def test_a_reference_past_the_start_hold_skips_its_steps_and_keeps_its_hold(demos, tmp_path):
    from dwamlib.deploy.executor import hold_ticks
    from dwamlib.fr3 import CONTROL_DT

    steps = load_steps(demos)
    assert (steps.step[fixed_window_steps(steps, 3, first_step=8)] >= 8).all()
    cfg = TrainConfig(steps=4, batch_size=8, lr=1e-3, warmup=1, ckpt_every=4)
    cfg.progress = False
    policy = train_reference("oracle_token", demos, tmp_path / "h", cfg, first_step=8)
    episodes = len(DemoDataset(demos, "train"))
    assert policy.meta["train"]["samples"] == len(steps) - 8 * episodes
    assert policy.meta["train"]["first_step"] == 8
    assert policy.hold_start == 0.0
    policy.with_hold_start(0.4).save(tmp_path / "h" / "policy")
    again = ReferencePolicy.load(tmp_path / "h" / "policy")
    assert again.hold_start == 0.4 and hold_ticks(again, CONTROL_DT) == round(0.4 / CONTROL_DT)
    with pytest.raises(ValueError, match="hold_start"):
        again.with_hold_start(-1.0)
    with pytest.raises(ValueError, match="first_step"):
        train_reference("oracle_token", demos, tmp_path / "bad", cfg, first_step=-2)


def test_a_reference_run_resumed_with_another_sample_pool_is_refused(demos, tmp_path):
    from dwamlib.train.state import CheckpointMismatch

    cfg = TrainConfig(steps=4, batch_size=8, lr=1e-3, warmup=1, ckpt_every=2)
    cfg.progress = False
    train_reference("oracle_token", demos, tmp_path / "r", cfg, windows_per_episode=2)
    longer = TrainConfig(steps=8, batch_size=8, lr=1e-3, warmup=1, ckpt_every=2)
    longer.progress = False
    with pytest.raises(CheckpointMismatch, match="sample_pool"):
        train_reference("oracle_token", demos, tmp_path / "r", longer, windows_per_episode=3)
    with pytest.raises(CheckpointMismatch, match="sample_pool"):
        train_reference("oracle_token", demos, tmp_path / "r", longer, first_step=4)
    again = train_reference("oracle_token", demos, tmp_path / "r", longer, windows_per_episode=2)
    assert again.meta["train"]["steps"] == 8
