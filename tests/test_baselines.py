"""The reference policies train and act on a tiny dataset, through the project's evaluator."""

import json

import numpy as np
import pytest

from dwamlib.baselines import REFERENCES, ReferencePolicy, train_reference
from dwamlib.baselines.data import load_steps
from dwamlib.baselines.policy import task_of_instruction
from dwamlib.dataset import CollectConfig, collect
from dwamlib.eval import EvalConfig, evaluate
from dwamlib.fr3 import PRIVILEGED_FIELDS, relative_target
from dwamlib.sim import make_env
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
    rate: the fields AUX_TARGET_FIELDS are made of (fr3.relative_target)."""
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
