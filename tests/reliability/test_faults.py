"""Faults a user or a broken machine produces, one test per class: each is refused with an error
that names the input and the fix, and nothing already on disk is lost."""

import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from dwamlib.__main__ import _parser
from dwamlib.dataset import CollectConfig, DemoDataset, collect
from dwamlib.dataset.format import Episode, is_complete, load_episode, save_episode
from dwamlib.model import ModelConfig
from dwamlib.model.checkpoint import CheckpointError
from dwamlib.train.stages import build_policy_model
from dwamlib.train.state import CheckpointMismatch, state_digest
from dwamlib.train.trainer import NonFiniteLossError, TrainConfig, Trainer

# --------------------------------------------------------------------------------------------
# unclear or late errors: zero and non-finite options


@pytest.mark.parametrize(
    "argv, option",
    [
        (["collect", "--episodes", "0", "--out", "x"], "--episodes"),
        (["train", "--data", "d", "--out", "o", "--steps", "0"], "--steps"),
        (["train", "--data", "d", "--out", "o", "--batch-size", "0"], "--batch-size"),
        (["deploy", "--checkpoint", "c", "--latency", "nan"], "--latency"),
        (["deploy", "--checkpoint", "c", "--seconds", "-1"], "--seconds"),
        (["experiment", "ablation", "--runs", "r", "--out", "o", "--trials", "0"], "--trials"),
    ],
)
def test_zero_or_non_finite_options_are_refused_by_name(argv, option, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert option in err and "finite number" in err


def test_collect_offers_exactly_the_scenes_visual_shifts(capsys):
    """``collect --visual-shift`` offers ``dwamlib.choices.SCENE_CHOICES``, which are the scene's
    own styles (``sim.scene.VISUAL_SHIFTS``) and 'randomised'; a wrong name is refused with the
    list."""
    from dwamlib.choices import RANDOMISED, SCENE_CHOICES
    from dwamlib.sim.scene import VISUAL_SHIFTS

    assert set(SCENE_CHOICES) == {k for k in VISUAL_SHIFTS if k is not None} | {RANDOMISED}
    for shift in SCENE_CHOICES:
        args = _parser().parse_args(["collect", "--out", "x", "--visual-shift", shift])
        assert args.visual_shift == shift
    with pytest.raises(SystemExit):
        _parser().parse_args(["collect", "--out", "x", "--visual-shift", "fog"])
    err = capsys.readouterr().err
    assert "fog" in err and all(repr(s) in err for s in SCENE_CHOICES)


def test_cli_offers_exactly_the_registrys_experiments(capsys):
    """``experiment NAME`` offers ``dwamlib.choices.EXPERIMENT_NAMES``, the registry's names in
    its order (checked again when the registry is imported), and refuses another name."""
    from dwamlib.choices import EXPERIMENT_NAMES, check_names
    from dwamlib.eval.experiments import DIAGNOSTICS, EXPERIMENTS

    assert (*EXPERIMENTS, *DIAGNOSTICS) == EXPERIMENT_NAMES
    for name in EXPERIMENT_NAMES:
        assert _parser().parse_args(["experiment", name, "--runs", "r", "--out", "o"]).name == name
    with pytest.raises(SystemExit):
        _parser().parse_args(["experiment", "ablations", "--runs", "r", "--out", "o"])
    assert "ablations" in capsys.readouterr().err
    with pytest.raises(RuntimeError, match="dwamlib/choices.py"):
        check_names("a registry", ("ablation", "extra"), ("ablation",))


# --------------------------------------------------------------------------------------------
# bad data: non-finite demonstrations, damaged episodes


def _episode(t=6, nan_at=None):
    rng = np.random.default_rng(0)
    action = rng.normal(size=(t, 8)).astype(np.float32)
    if nan_at is not None:
        action[nan_at, 2] = np.nan
    return Episode(
        {"head": rng.integers(0, 255, (t, 8, 8, 3), dtype=np.uint8)},
        rng.normal(size=(t, 8)).astype(np.float32),
        action,
        np.arange(t) * 0.05,
        np.zeros((t, 9)),
        {"task": "line_cube", "seed": 0},
    )


def test_non_finite_demonstrations_are_refused_with_the_file_and_step(tmp_path):
    with pytest.raises(ValueError, match=r"action has non-finite values .* step 3"):
        save_episode(tmp_path / "a.npz", _episode(nan_at=3))
    # a file written by something else, with NaN actions inside
    ep = _episode(nan_at=4)
    arrays = {"image_head": ep.images["head"], "state": ep.state, "action": ep.action}
    arrays.update(time=ep.time, qpos=ep.qpos, meta=np.array(json.dumps(ep.meta)))
    np.savez(tmp_path / "b.npz", format_version=np.array(1), **arrays)
    with pytest.raises(ValueError, match=r"b\.npz.*action has non-finite values .* step 4"):
        load_episode(tmp_path / "b.npz")
    assert not is_complete(tmp_path / "b.npz")


def test_a_damaged_episode_is_not_complete_and_names_its_file(tmp_path):
    path = save_episode(tmp_path / "e.npz", _episode(t=40))
    assert is_complete(path)
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 64] = bytes(64)  # compressed image bytes overwritten
    path.write_bytes(bytes(data))
    assert not is_complete(path)  # a resumed collection records it again
    with pytest.raises(ValueError, match=r"e\.npz is not a readable dwamlib episode.*rerun"):
        load_episode(path)


# --------------------------------------------------------------------------------------------
# reruns into existing folders


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults") / "demos"
    collect(["line_cube"], 2, root, workers=1, progress=False)
    return root


def test_collect_never_writes_over_a_foreign_manifest(tmp_path):
    art = tmp_path / "data"
    art.mkdir()
    shipped = {"date": "2026-12-14", "files": {"descriptor_stats.json": {"bytes": 1}}}
    (art / "manifest.json").write_text(json.dumps(shipped))
    (art / "descriptor_stats.json").write_text("{}")
    before = {p.name: p.read_bytes() for p in art.iterdir()}
    with pytest.raises(ValueError, match=r"manifest\.json is not a dataset manifest.*new folder"):
        collect(["line_cube"], 1, art, workers=1, progress=False)
    assert {p.name: p.read_bytes() for p in art.iterdir()} == before  # untouched


def test_a_rerun_with_other_settings_is_refused_with_the_difference(dataset):
    before = (dataset / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match=r"image_size: the folder has \[64, 64\].*\[96, 96\]"):
        collect(["line_cube"], 2, dataset, cfg=CollectConfig(image_size=(96, 96)), workers=1)
    with pytest.raises(ValueError, match="task_motion"):
        collect(["line_cube"], 2, dataset, cfg=CollectConfig(trajectory="domino-1"), workers=1)
    assert (dataset / "manifest.json").read_bytes() == before
    # the same settings resume (nothing recorded again)
    out = collect(["line_cube"], 2, dataset, workers=1, progress=False)
    assert out["skipped"] == 2 and out["collected"] == 0


# --------------------------------------------------------------------------------------------
# identity of what a resumed run or a result reuses


def test_the_fingerprint_covers_content_and_motion(dataset, tmp_path):
    base = DemoDataset(dataset).fingerprint()
    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    assert DemoDataset(copy).fingerprint() == base  # the same content is the same dataset
    name = DemoDataset(copy).entries[0]["name"]
    ep = load_episode(copy / "episodes" / f"{name}.npz")
    ep.images = {k: 255 - v for k, v in ep.images.items()}  # same name and length, other frames
    save_episode(copy / "episodes" / f"{name}.npz", ep)
    assert DemoDataset(copy).fingerprint() != base
    m = json.loads((dataset / "manifest.json").read_text())
    m["motion"]["policy_stride"] *= 2  # the same episodes, another motion configuration
    other = tmp_path / "other"
    shutil.copytree(dataset, other)
    (other / "manifest.json").write_text(json.dumps(m))
    assert DemoDataset(other).fingerprint() != base


class _Linear:
    """A one-parameter trainer target: loss (w - 3)^2, NaN from step ``nan_at`` on."""

    def __init__(self, nan_at=None):
        self.w = torch.nn.Linear(1, 1, bias=False)
        self.nan_at = nan_at

    def loss(self, step, micro, rank, world):
        v = (self.w.weight.sum() - 3.0) ** 2
        if self.nan_at is not None and step + 1 >= self.nan_at:
            v = v * float("nan")
        return {"loss": v}


def _trainer(run, steps, target, **meta):
    cfg = TrainConfig(steps=steps, lr=0.1, warmup=0, log_every=1, ckpt_every=2, progress=False)
    return Trainer(
        run,
        cfg,
        {"w": target.w},
        [{"params": list(target.w.parameters())}],
        target.loss,
        {"stage": "toy", **meta},
    )


def test_a_non_finite_loss_stops_training_before_the_weights_are_hit(tmp_path):
    target = _Linear(nan_at=4)
    tr = _trainer(tmp_path / "run", 6, target)
    with pytest.raises(NonFiniteLossError, match=r"toy: non-finite .*loss.* at step 4"):
        tr.fit()
    assert torch.isfinite(target.w.weight).all()
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("step_*")) == [
        "step_0000002"
    ]


def test_resume_refuses_another_vae_and_names_it(tmp_path):
    _trainer(tmp_path / "run", 2, _Linear(), vae="aaaa").fit()
    with pytest.raises(CheckpointMismatch, match=r"vae is 'aaaa' in the checkpoint but 'bbbb'"):
        _trainer(tmp_path / "run", 4, _Linear(), vae="bbbb").fit()
    a, b = ModelConfig.tiny(), ModelConfig.tiny()
    from dwamlib.model import CausalVideoVAE

    torch.manual_seed(0)
    v1 = CausalVideoVAE(a.vae)
    torch.manual_seed(1)
    v2 = CausalVideoVAE(b.vae)
    assert state_digest(v1) != state_digest(v2) and state_digest(v1) == state_digest(v1)


def test_resume_falls_back_to_the_newest_intact_checkpoint_and_logs_each_step_once(tmp_path):
    run = tmp_path / "run"
    _trainer(run, 4, _Linear()).fit()  # checkpoints at 2 and 4
    w = run / "checkpoints" / "step_0000004" / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:-20])
    t = _trainer(run, 6, _Linear())
    with pytest.warns(UserWarning, match="step_0000004 is damaged"):
        t.fit()
    assert t.resumed_from.name == "step_0000002"
    steps = [int(float(r.split(",")[-1])) for r in (run / "log.csv").read_text().split()[1:]]
    assert steps == [1, 2, 3, 4, 5, 6]  # rows 3-4 of the first run were dropped, written again
    # every checkpoint damaged: refused, with the folder to delete
    for w in run.glob("checkpoints/step_*/weights.safetensors"):
        w.write_bytes(b"x")
    with pytest.raises(CheckpointError, match="every checkpoint"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _trainer(run, 8, _Linear()).fit()


def test_two_fresh_stage2_models_start_from_the_same_weights():
    cfg = ModelConfig.tiny()
    torch.manual_seed(123)
    video = build_policy_model(cfg, _video_state(cfg), None).video.state_dict()
    torch.manual_seed(7)  # whatever the global RNG did before
    a = build_policy_model(cfg, video, None)
    torch.manual_seed(99)
    b = build_policy_model(cfg, video, None)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def _video_state(cfg):
    from dwamlib.model import DynamicWAM

    return DynamicWAM(cfg).video.state_dict()


# --------------------------------------------------------------------------------------------
# the safety layer trusts nothing the robot reports


def test_safety_layer_holds_on_bad_readings_and_clips_the_final_command():
    from dwamlib.deploy import SafetyLayer
    from dwamlib.sim.robot import HOME_Q, Q_MAX

    s = SafetyLayer(dt=0.05)
    good = np.concatenate([HOME_Q, [1.0]])
    assert s.check_state(good)
    for bad in (
        np.full(8, np.nan),
        np.concatenate([HOME_Q[:6], [np.inf], [1.0]]),
        np.concatenate([Q_MAX + 0.5, [1.0]]),
        np.zeros(7),
    ):
        assert not s.check_state(bad)
    assert s.refused_state == 4
    act = np.concatenate([HOME_Q, [1.0]])
    assert s.filter(act, np.full(7, np.nan)) is None  # a NaN last command: hold, never NaN out
    assert s.filter(act, Q_MAX + 0.5) is None  # far outside the limits: hold
    q, _ = s.filter(np.concatenate([Q_MAX + 1, [1.0]]), Q_MAX + 0.01)  # just outside: clipped
    assert np.all(q <= Q_MAX)


class _BadReadings:
    """A MujocoRobot whose first ``n`` readings are NaN; logs every command it is sent."""

    def __init__(self, robot, n=6):
        self.robot, self.n, self.reads, self.commands, self.holds = robot, n, 0, [], 0
        self.instruction = robot.instruction

    def read_state(self):
        self.reads += 1
        s = self.robot.read_state()
        return np.full(8, np.nan) if self.reads <= self.n else s

    def read_images(self):
        return self.robot.read_images()

    def command(self, q, gripper):
        self.commands.append(np.concatenate([q, [gripper]]))
        self.robot.command(q, gripper)

    def hold(self):
        self.holds += 1
        self.robot.hold()

    def now(self):
        return self.robot.now()

    @property
    def done(self):
        return self.robot.done

    def end_thread(self):
        self.robot.end_thread()


def test_realcore_holds_while_the_robot_reports_nan_and_never_sends_one():
    from dwamlib.deploy import RealCore
    from dwamlib.policy import Policy
    from dwamlib.sim import MujocoRobot, make_env

    inner = MujocoRobot(make_env("line_cube", seed=0, clock="realtime", cameras=("head",)))
    robot = _BadReadings(inner, n=8)
    core = RealCore(Policy.untrained(seed=0), robot, inner.instruction, execution="realcore")
    out = core.run(1.5)
    assert out["refused_state"] >= 8 - 1  # the warm-up read one of them
    assert robot.commands and np.isfinite(np.asarray(robot.commands)).all()
    assert not any(core.trace.executed[:6])  # held while the readings were NaN
    inner.close()


# --------------------------------------------------------------------------------------------
# inputs that would silently give a wrong chunk or a NaN model


def test_policy_refuses_a_float_image_and_a_nan_state():
    from dwamlib.policy import Policy

    pol = Policy.untrained(seed=0)
    hist = pol.new_history()
    img = np.zeros((64, 64, 3), np.uint8)
    hist.push(img, 0.0)
    obs = hist.observation()
    state = np.zeros(8)
    with pytest.raises(ValueError, match=r"'head' image must be .* uint8 .*float"):
        pol.query({"head": img.astype(np.float32) / 255}, state, obs, "pick it up")
    with pytest.raises(ValueError, match="state must be 8 finite values"):
        pol.query({"head": img}, np.full(8, np.nan), obs, "pick it up")


def test_normalisers_refuse_nan_and_the_text_cache_recomputes_a_bad_entry(tmp_path):
    from dwamlib.model.inputs import Normalizer
    from dwamlib.model.text import TextEncoder

    with pytest.raises(ValueError, match="finite"):
        Normalizer.fit(np.array([[0.0, 1.0], [np.nan, 2.0]]))
    constant = Normalizer.fit(np.ones((4, 2)))  # a dimension that never varied
    assert constant.normalise(np.ones(2)).tolist() == [0.0, 0.0]
    assert constant.normalise(np.full(2, 1.5)).tolist() == [0.5, 0.5]  # not 5000
    enc = TextEncoder(cache_dir=tmp_path)
    good = enc.token_embeddings("pick up the cube")
    path = enc._path("pick up the cube")
    np.save(path, np.full((3, 384), np.nan, np.float32))
    with pytest.warns(UserWarning, match="recomputing"):
        again = TextEncoder(cache_dir=tmp_path).token_embeddings("pick up the cube")
    np.testing.assert_allclose(again, good, atol=1e-5)


def test_deploy_refuses_a_folder_as_out_before_running_and_writes_strict_json(tmp_path):
    from dwamlib.eval.deploy import deploy
    from dwamlib.policy import Policy

    ckpt = Policy.untrained(seed=0).save(tmp_path / "policy")
    folder = tmp_path / "results"
    folder.mkdir()
    t0 = __import__("time").perf_counter()
    with pytest.raises(IsADirectoryError, match="is a folder: give a file"):
        deploy(ckpt, "line_cube", out=folder, clock="sim", seconds=5.0, live=False)
    assert __import__("time").perf_counter() - t0 < 5.0  # refused before the episode ran
    out = tmp_path / "new" / "run.json"
    deploy(ckpt, "line_cube", execution="sync", out=out, clock="sim", seconds=0.5, live=False)
    text = out.read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))


def test_timestamps_in_milliseconds_are_refused_not_read_as_seconds():
    from dwamlib.motion import MotionHistory

    h = MotionHistory()
    frame = np.zeros((64, 64, 3), np.uint8)
    h.push(frame, 0.0)
    h.push(frame, 0.05)  # seconds: fine
    with pytest.raises(ValueError, match="not milliseconds or nanoseconds"):
        h.push(frame, 100.0)  # 50 ms steps written in ms
    ep = _episode()
    ep.time = np.arange(len(ep.time)) * 50.0
    with pytest.raises(ValueError, match="seconds"):
        ep.validate()


def test_a_foreign_manifest_is_named_when_a_dataset_is_opened(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"files": {}}))
    with pytest.raises(ValueError, match=r"manifest\.json is not a dataset manifest.*lacks"):
        DemoDataset(tmp_path)
    (tmp_path / "manifest.json").write_text("{oops")
    with pytest.raises(ValueError, match="not valid JSON"):
        DemoDataset(tmp_path)


def test_names_from_manifests_never_become_paths_outside_the_folder(tmp_path):
    """An episode name ``../../x`` in a manifest: opening the dataset, linking it as a base
    and renaming a sampler's policy are refused by name, and nothing is linked outside."""
    from dwamlib.dataset.collect import link_episodes
    from dwamlib.utils.checks import check_name

    entry = {"name": "../../x", "task": "tt_cube", "split": "train", "success": True, "steps": 3}
    manifest = {"motion": {}, "flow_camera": "head", "episodes": [entry]}
    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"name '\.\./\.\./x' is not a plain file name"):
        DemoDataset(tmp_path / "base")
    with pytest.raises(ValueError, match="not a plain file name"):
        link_episodes(tmp_path / "base", tmp_path / "out")
    assert not any(p.is_symlink() for p in tmp_path.rglob("*"))
    for bad in ("a/b", ".hidden", "..", "", "x\\y", 3):
        with pytest.raises(ValueError):
            check_name(bad, "a name")
    assert check_name("tt_cube_s000001", "a name") == "tt_cube_s000001"


# --------------------------------------------------------------------------------------------
# checkpoints that cannot be verified, results that belong to another policy


def test_an_edited_meta_or_a_missing_hash_is_refused(tmp_path):
    from dwamlib.policy import Policy

    folder = Policy.untrained(seed=0).save(tmp_path / "p")
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    edited = {**meta, "camera": "side"}
    meta_path.write_text(json.dumps(edited))
    with pytest.raises(CheckpointError, match="changed after it was written"):
        Policy.load(folder)
    for key in ("weights_sha256", "meta_sha256"):
        meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != key}))
        with pytest.raises(CheckpointError, match=f"no {key}: .*cannot be verified"):
            Policy.load(folder)
    meta_path.write_text(json.dumps(meta))
    assert Policy.load(folder).camera == "head"


def test_trials_of_another_policy_under_the_same_name_are_not_reused(tmp_path):
    from dwamlib.policy import Policy
    from dwamlib.rollout import EvalConfig, evaluate

    a = Policy.untrained(seed=0).save(tmp_path / "a")
    b = Policy.untrained(seed=1).save(tmp_path / "b")
    cfg = EvalConfig(max_seconds=0.3)
    rows_file = tmp_path / "trials.jsonl"
    first = evaluate({"full": a}, ["line_cube"], 1, cfg, out=rows_file, workers=1, progress=False)
    again = evaluate({"full": a}, ["line_cube"], 1, cfg, out=rows_file, workers=1, progress=False)
    assert again[0]["policy_id"] == first[0]["policy_id"]
    assert len(rows_file.read_text().splitlines()) == 1  # the same policy: reused
    other = evaluate({"full": b}, ["line_cube"], 1, cfg, out=rows_file, workers=1, progress=False)
    assert other[0]["policy_id"] != first[0]["policy_id"]
    assert len(rows_file.read_text().splitlines()) == 2  # evaluated anew, not reused


# --------------------------------------------------------------------------------------------
# round 3: pair-atomic saves, settings checked where they are made, names never paths, modes


def test_a_save_killed_between_weights_and_meta_leaves_the_old_checkpoint_loadable(
    tmp_path, monkeypatch
):
    from dwamlib.model import checkpoint
    from dwamlib.policy import Policy

    folder = tmp_path / "policy"
    old = Policy.untrained(seed=0)
    old.save(folder)
    new = Policy.untrained(seed=1)

    def killed(path, obj, **kw):  # the process dies after the weights, before meta.json
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "atomic_write_json", killed)
    with pytest.raises(KeyboardInterrupt):
        new.save(folder)
    monkeypatch.undo()
    back = Policy.load(folder)  # the weights are the new one's, the pair the old one's
    w = "action.head.weight"
    assert torch.equal(back.model.state_dict()[w], old.model.state_dict()[w])
    new.save(folder)  # a later save completes and takes the place of both
    assert torch.equal(Policy.load(folder).model.state_dict()[w], new.model.state_dict()[w])
    assert not (folder / checkpoint.PREVIOUS).exists()


def test_files_keep_the_umask_while_other_threads_write(tmp_path):
    import os
    import stat
    import threading

    from dwamlib.utils.io import atomic_write_bytes

    stop, seen = threading.Event(), []

    def create():  # files made the ordinary way beside the atomic writer
        i = 0
        while not stop.is_set():
            p = tmp_path / f"plain{i % 50}"
            p.unlink(missing_ok=True)
            with open(p, "w"):
                pass
            seen.append(stat.S_IMODE(os.stat(p).st_mode))
            i += 1

    t = threading.Thread(target=create)
    t.start()
    try:
        for i in range(2000):
            atomic_write_bytes(tmp_path / f"atomic{i % 20}", b"x")
    finally:
        stop.set()
        t.join()
    assert seen and all(m & 0o002 == 0 for m in seen)  # never world-writable
    assert stat.S_IMODE(os.stat(tmp_path / "atomic0").st_mode) & 0o002 == 0


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda c: c(num_steps=0), "num_steps"),
        (lambda c: c(num_steps=2.5), "num_steps"),
        (lambda c: c(max_seconds=-1.0), "max_seconds"),
        (lambda c: c(max_seconds=float("nan")), "max_seconds"),
    ],
)
def test_eval_settings_are_checked_where_they_are_made(make, match):
    from dwamlib.eval import EvalConfig

    with pytest.raises(ValueError, match=match):
        make(EvalConfig)


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(trials=2.5), "trials"),
        (dict(workers=0), "workers"),
        (dict(latencies=()), "latencies"),
        (dict(max_seconds=float("nan")), "max_seconds"),
    ],
)
def test_protocol_settings_are_checked_where_they_are_made(tmp_path, changes, match):
    from dwamlib.eval import Protocol

    with pytest.raises(ValueError, match=match):
        Protocol(tmp_path, **changes)


def test_eval_num_steps_reaches_the_sampler(tmp_path):
    from dwamlib.policy import Policy
    from dwamlib.rollout import _load

    folder = str(Policy.untrained(seed=0).save(tmp_path / "p"))
    assert _load(folder).sampler.sampling_steps == 10  # the policy's own
    one = _load(folder, 1)  # what a trial under EvalConfig(num_steps=1) samples with
    assert (one.sampler.sampling_steps, one.sampler.cached_video_steps) == (1, 1)


def test_a_pretrained_name_is_never_a_path_and_a_hold_is_never_a_bool():
    from dwamlib.policy import Policy

    with pytest.raises(ValueError, match="unknown variant '../../../x'"):
        Policy.load_pretrained("../../../x")
    with pytest.raises(ValueError, match="hold_start"):
        Policy.untrained().with_hold_start(True)


def test_trials_of_a_file_that_holds_more_return_only_those_asked_for(tmp_path):
    from dwamlib.eval import EvalConfig, evaluate
    from dwamlib.policy import Policy

    folder = Policy.untrained(seed=0).save(tmp_path / "p")
    cfg, out = EvalConfig(max_seconds=0.3), tmp_path / "trials.jsonl"
    two = evaluate({"p": folder}, ["line_cube"], 2, cfg, out=out, workers=1, progress=False)
    one = evaluate({"p": folder}, ["line_cube"], 1, cfg, out=out, workers=1, progress=False)
    assert len(two) == 2 and len(one) == 1 and one[0]["seed"] == two[0]["seed"]
    # a file that holds a trial twice (two writers before the lock) counts it once
    lines = out.read_text().splitlines()
    out.write_text("\n".join(lines + lines) + "\n")
    again = evaluate({"p": folder}, ["line_cube"], 2, cfg, out=out, workers=1, progress=False)
    assert [r["seed"] for r in again] == [r["seed"] for r in two]


def test_a_second_writer_of_a_trial_file_is_refused_by_name(tmp_path):
    """While one evaluation holds a trial file, another one on it stops at once, naming it,
    and writes nothing; once the first is done the file is free again."""
    from dwamlib.eval import EvalConfig, evaluate
    from dwamlib.policy import Policy
    from dwamlib.utils.io import exclusive

    folder = Policy.untrained(seed=0).save(tmp_path / "p")
    out = tmp_path / "trials.jsonl"
    with exclusive(out, "a test"):
        code = (
            "import sys; from dwamlib.eval import EvalConfig, evaluate; "
            f"evaluate({{'p': {str(folder)!r}}}, ['line_cube'], 1, EvalConfig(max_seconds=0.3), "
            f"out={str(out)!r}, workers=1, progress=False)"
        )
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert res.returncode != 0 and "trials.jsonl is being written by another evaluation" in (
            res.stderr
        )
        assert not out.exists()
    rows = evaluate({"p": folder}, ["line_cube"], 1, EvalConfig(max_seconds=0.3), out=out,
                    workers=1, progress=False)  # fmt: skip
    assert len(rows) == 1


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(cameras=("head", "sidee")), "cameras"),
        (dict(cameras=("side",)), "flow_camera"),
        (dict(trajectory="domino-4"), "trajectory"),
        (dict(hold_start=float("nan")), "hold_start"),
    ],
)
def test_collect_settings_are_checked_before_anything_is_written(tmp_path, changes, match):
    out = tmp_path / "demos"
    with pytest.raises(ValueError, match=match):
        collect(["line_cube"], 1, out, cfg=CollectConfig(**changes), workers=1, progress=False)
    assert not out.exists()  # the corrected rerun is not refused


def test_a_query_checks_the_history_the_frame_and_the_state_against_the_policy():
    from dataclasses import replace

    from dwamlib.fr3 import HOME_Q
    from dwamlib.motion import MotionConfig, MotionHistory
    from dwamlib.policy import Policy

    policy = Policy.untrained()
    frame = np.zeros((64, 64, 3), np.uint8)
    state = np.concatenate([HOME_Q, [1.0]])

    def history(cfg):
        h = MotionHistory(cfg)
        for i in range(12):
            h.push(frame, 0.05 * i)
        return h.observation()

    ok = history(policy.motion_cfg)
    assert policy.query({"head": frame}, state, ok, "pick").shape == (16, 8)
    with pytest.raises(ValueError, match="stride"):
        policy.query({"head": frame}, state, history(MotionConfig(policy_stride=2)), "pick")
    with pytest.raises(ValueError, match="K = 4"):
        short = replace(ok, intervals=ok.intervals[:2])
        policy.query({"head": frame}, state, short, "pick")
    with pytest.raises(ValueError, match="stretched"):
        policy.query({"head": np.zeros((64, 96, 3), np.uint8)}, state, ok, "pick")
    far = state.copy()
    far[0] = 100.0
    with pytest.raises(ValueError, match="joint 1 is 100 rad"):
        policy.query({"head": frame}, far, ok, "pick")
    with pytest.raises(ValueError, match="8 numbers"):
        policy.query({"head": frame}, ["a"] * 8, ok, "pick")
    with pytest.raises(TypeError, match="camera -> "):
        policy.query(frame, state, ok, "pick")


def test_misshapen_files_are_refused_naming_the_file_and_the_field(dataset, tmp_path):
    from dwamlib.motion.history import EpisodeMotion

    src = next((dataset / "motion").glob("*.npz"))
    cut = tmp_path / "cut.npz"
    cut.write_bytes(src.read_bytes()[:200])  # a truncated motion file
    with pytest.raises(ValueError, match="cut.npz is not a readable motion file"):
        EpisodeMotion.load(cut)
    for name, change, match in [
        ("not_a_list", lambda m: m.update(episodes={"a": 1}), "'episodes' must be a list"),
        ("no_steps", lambda m: m["episodes"][0].pop("steps"), r"entry 0 .* lacks \['steps'\]"),
    ]:
        bad = tmp_path / name
        shutil.copytree(dataset, bad, symlinks=True)
        m = json.loads((bad / "manifest.json").read_text())
        change(m)
        (bad / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(ValueError, match=match):
            DemoDataset(bad)


def test_an_episode_meta_that_is_not_a_dict_is_refused_before_it_is_written(tmp_path):
    t = 3
    ep = Episode(
        {"head": np.zeros((t, 8, 8, 3), np.uint8)},
        np.zeros((t, 8), np.float32),
        np.zeros((t, 8), np.float32),
        np.arange(t) * 0.05,
        np.zeros((t, 9)),
        ["task", "line_cube"],
    )
    with pytest.raises(ValueError, match="meta must be a dict"):
        save_episode(tmp_path / "e.npz", ep)
    assert not (tmp_path / "e.npz").exists()


def test_a_trial_file_line_that_is_not_a_trial_is_run_again(tmp_path):
    from dwamlib.rollout import _read_rows

    path = tmp_path / "trials.jsonl"
    good = {"name": "p", "task": "line_cube", "seed": 10000, "success": True, "config": "{}"}
    path.write_text("\n".join([json.dumps([1, 2]), json.dumps({"name": "p"}), json.dumps(good)]))
    assert _read_rows(path) == [good]


def test_a_chunk_of_the_wrong_shape_is_refused_on_delivery_and_never_queued():
    from dwamlib.deploy.executor import ChunkExecutor

    ex = ChunkExecutor("rtc")
    assert ex.deliver(np.zeros((16, 7)), 0) is None  # one joint short
    assert ex.deliver(np.zeros((3, 8)), 0) is None  # three actions
    assert ex.refused == 2 and not len(ex.queue.remaining())
    assert ex.deliver(np.zeros((16, 8)), 0) == 0  # the right shape is taken


def test_one_latency_spike_does_not_freeze_the_next_prefixes():
    from dwamlib.rtc import LatencyTracker

    lt = LatencyTracker(window=10)
    for lat in [0.2] * 5 + [0.89] + [0.2] * 3:  # one slow query among ordinary ones
        lt.record(lat)
    assert lt.estimate() == pytest.approx(0.2)  # not the spike: d stays that of 0.2 s
    lt.record(0.85)  # two slow ones: the machine is slower now, and the estimate follows
    assert lt.estimate() == pytest.approx(0.85)
