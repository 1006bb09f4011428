"""The trainer and the stages: what changes, losses fall, data parallel = one process, resume."""

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from dwamlib.model import DynamicWAM, ModelConfig
from dwamlib.model.checkpoint import CheckpointError, load_checkpoint
from dwamlib.model.dynamicwam import VideoExpert
from dwamlib.train import stages
from dwamlib.train.trainer import TrainConfig


def tc(steps, **kw):
    base = dict(
        steps=steps, batch_size=4, warmup=2, ckpt_every=100, log_every=1, progress=False, lr=2e-3
    )
    base.update(kw)
    return TrainConfig(**base)


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before, module):
    after = module.state_dict()
    return {k for k in before if not torch.equal(before[k], after[k])}


def fresh_model(variant="full"):
    torch.manual_seed(0)
    return DynamicWAM(ModelConfig.tiny(variant=variant))


def test_stage2_changes_only_the_action_expert(batcher, tmp_path):
    model = fresh_model()
    v0, a0, vae0 = snapshot(model.video), snapshot(model.action), snapshot(batcher.vae)
    stages.train_policy(batcher, tmp_path / "s2", tc(3), variant="full", stage=2, model=model)
    assert not changed(v0, model.video)  # every video parameter bit-identical
    moved = changed(a0, model.action)
    assert any(k.startswith("kinematic.") for k in moved) and any("blocks" in k for k in moved)
    assert not changed(vae0, batcher.vae)


def test_stage3_changes_both_experts_and_never_the_vae(batcher, tmp_path):
    model = fresh_model()
    v0, a0, vae0 = snapshot(model.video), snapshot(model.action), snapshot(batcher.vae)
    stages.train_policy(batcher, tmp_path / "s3", tc(3), variant="full", stage=3, model=model)
    assert changed(v0, model.video) and changed(a0, model.action)
    assert not changed(vae0, batcher.vae)


def test_initialisation_keeps_video_and_action_but_not_kinematic(batcher):
    donor = fresh_model("flow_only")
    torch.manual_seed(1)
    model = stages.build_policy_model(
        ModelConfig.tiny(), donor.video.state_dict(), donor.action.state_dict()
    )
    for k, v in donor.video.state_dict().items():
        assert torch.equal(model.video.state_dict()[k], v)
    for k, v in donor.action.state_dict().items():
        assert torch.equal(model.action.state_dict()[k], v)
    assert model.action.kinematic is not None and donor.action.kinematic is None


class _FixedItems:
    """Always the same windows: a small fixed batch."""

    def __init__(self, stream, n):
        self.items = stream.global_items(0, n)
        self.per_epoch = n

    def global_items(self, step, batch):
        return self.items[:batch]


@pytest.mark.parametrize("stage", ["teacher", "distill", "policy2", "policy3"])
def test_the_loss_falls_on_a_small_fixed_batch(batcher, tmp_path, stage, monkeypatch):
    monkeypatch.setattr(batcher, "stream", _FixedItems(batcher.stream, 4))
    cfg = tc(30, lr=3e-3, warmup=3)
    if stage == "teacher":
        stages.train_teacher(
            batcher, tmp_path / "t", cfg, ModelConfig.teacher_tiny(video_layers=2, action_layers=2)
        )
        hist = json.loads((tmp_path / "t" / "history.json").read_text())
        key = "loss"
    elif stage == "distill":
        teacher = VideoExpert(ModelConfig.teacher_tiny())
        student = stages.distill(batcher, teacher, tmp_path / "d", cfg, pca_windows=4)
        hist = json.loads((tmp_path / "d" / "history.json").read_text())
        key = "gt"
        # the PCA statistics are stored with the distilled expert, exactly
        tensors, _ = load_checkpoint(tmp_path / "d" / "final")
        for k, v in student.pca.state_dict().items():
            assert torch.equal(tensors[f"pca.{k}"], v), k
    else:
        n = int(stage[-1])
        stages.train_policy(
            batcher, tmp_path / "p", cfg, variant="full", stage=n, model=fresh_model()
        )
        hist = json.loads((tmp_path / "p" / "history.json").read_text())
        key = "action"
    first = sum(h[key] for h in hist[:5]) / 5
    last = sum(h[key] for h in hist[-5:]) / 5
    assert last < 0.8 * first, (stage, first, last)


def test_vae_stage_loss_falls(demo_root, tmp_path):
    from dwamlib.dataset import DemoDataset

    # lr 2e-3: at 3e-3 this batch of 4 can spike near the end of 25 steps on some CPUs (AVX2
    # kernels: 0.58 -> 0.26 -> 0.85 -> 0.55); the median of the last five steps is the level
    stages.train_vae(DemoDataset(demo_root), tmp_path / "vae", tc(25, lr=2e-3, batch_size=4))
    hist = json.loads((tmp_path / "vae" / "history.json").read_text())
    last = sorted(h["reconstruction"] for h in hist[-5:])[2]
    assert last < 0.7 * hist[0]["reconstruction"]
    vae = stages.load_vae(tmp_path / "vae")
    assert all(not p.requires_grad for p in vae.parameters())


def test_interrupted_run_resumes_identically(batcher, tmp_path):
    full = fresh_model()
    stages.train_policy(
        batcher, tmp_path / "a", tc(6, ckpt_every=3), variant="full", stage=3, model=full
    )

    class Killed(Exception):
        pass

    def kill_at_4(step, logged):
        if step == 4:
            raise Killed

    from dwamlib.train import trainer as trainer_mod

    original = trainer_mod.Trainer.__init__

    def patched(self, *a, **kw):
        original(self, *a, **kw)
        self.on_step = kill_at_4

    part = fresh_model()
    trainer_mod.Trainer.__init__ = patched
    try:
        with pytest.raises(Killed):
            stages.train_policy(
                batcher, tmp_path / "b", tc(6, ckpt_every=3), variant="full", stage=3, model=part
            )
    finally:
        trainer_mod.Trainer.__init__ = original
    assert (tmp_path / "b" / "checkpoints" / "latest").read_text().strip() == "step_0000003"
    resumed = fresh_model()  # a new process would start from scratch and resume from disk
    stages.train_policy(
        batcher, tmp_path / "b", tc(6, ckpt_every=3), variant="full", stage=3, model=resumed
    )
    for k, v in full.state_dict().items():
        assert torch.equal(resumed.state_dict()[k], v), k


def test_mismatching_or_corrupted_checkpoint_raises(batcher, tmp_path):
    stages.train_policy(
        batcher, tmp_path / "r", tc(2, ckpt_every=1), variant="full", stage=2, model=fresh_model()
    )
    with pytest.raises(CheckpointError, match="variant"):
        stages.train_policy(
            batcher,
            tmp_path / "r",
            tc(3),
            variant="flow_only",
            stage=2,
            model=fresh_model("flow_only"),
        )
    # the same data read through other windows is another run (named, not resumed)
    from dwamlib.train.data import LatentBatcher

    other = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, text=batcher.text, first_step=2)
    with pytest.raises(CheckpointError, match="windows is .*first_step.* but"):
        stages.train_policy(
            other, tmp_path / "r", tc(3), variant="full", stage=2, model=fresh_model()
        )
    # a damaged newest checkpoint: the run says so and resumes from the previous intact one
    w = tmp_path / "r" / "checkpoints" / "step_0000002" / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:-50])
    with pytest.warns(UserWarning, match="step_0000002.*damaged"):
        stages.train_policy(
            batcher, tmp_path / "r", tc(3), variant="full", stage=2, model=fresh_model()
        )
    assert (tmp_path / "r" / "checkpoints" / "latest").read_text().strip() == "step_0000003"
    # every checkpoint damaged: refused with the folder to delete named
    for w in (tmp_path / "r" / "checkpoints").glob("step_*/weights.safetensors"):
        w.write_bytes(w.read_bytes()[:-50])
    with pytest.raises(CheckpointError, match="every checkpoint .* is damaged"):
        with pytest.warns(UserWarning, match="damaged"):
            stages.train_policy(
                batcher, tmp_path / "r", tc(4), variant="full", stage=2, model=fresh_model()
            )


# ---------------------------------------------------------------------------------------------
# data parallel: two gloo processes on the same global batch end where one process ends


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, demo_root, cache, out):
    os.environ["DWAM_CACHE"] = cache
    import torch.distributed as dist

    from dwamlib.dataset import DemoDataset
    from dwamlib.model import CausalVideoVAE, VAEConfig
    from dwamlib.train.data import LatentBatcher

    torch.set_num_threads(1)
    if world > 1:
        dist.init_process_group(
            "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world
        )
    torch.manual_seed(0)
    vae = CausalVideoVAE(VAEConfig()).freeze()
    b = LatentBatcher(DemoDataset(demo_root), vae, ModelConfig.tiny())
    model = fresh_model()
    stages.train_policy(
        b, f"{out}/run{world}_{rank}", tc(3, batch_size=4), variant="full", stage=3, model=model
    )
    if rank == 0:
        save_file(
            {k: v.contiguous() for k, v in model.state_dict().items()},
            f"{out}/params_{world}.safetensors",
        )
    if world > 1:
        dist.destroy_process_group()


def test_two_gloo_processes_equal_one(demo_root, text_cache, tmp_path, batcher):
    batcher.text.encode([e["instruction"] for e in batcher.ds.entries])  # fill the disk cache
    ctx = mp.get_context("spawn")
    port = _free_port()
    procs = [
        ctx.Process(
            target=_worker, args=(r, 2, port, str(demo_root), str(text_cache), str(tmp_path))
        )
        for r in range(2)
    ]
    for p in procs:
        p.start()
    _worker(0, 1, 0, str(demo_root), str(text_cache), str(tmp_path))
    for p in procs:
        p.join(timeout=300)
        assert p.exitcode == 0
    one, two = (
        load_file(tmp_path / "params_1.safetensors"),
        load_file(tmp_path / "params_2.safetensors"),
    )
    worst = max((one[k] - two[k]).abs().max().item() for k in one)
    assert worst < 1e-5, worst  # tolerance: float32 summation order of the all-reduce
    assert any(not torch.equal(one[k], fresh_model().state_dict()[k]) for k in one)


def test_bf16_autocast_trains(batcher, tmp_path):
    model = fresh_model()
    stages.train_policy(
        batcher, tmp_path / "bf16", tc(3, bf16=True), variant="full", stage=3, model=model
    )
    hist = json.loads((tmp_path / "bf16" / "history.json").read_text())
    assert all(torch.isfinite(torch.tensor(h["loss"])) for h in hist)
    assert next(model.parameters()).dtype == torch.float32  # master weights stay float32


def pixel_estimator_cfg(cfg):
    """``cfg`` with the past-frame extension's estimator: the frame and the K past head frames."""
    from dataclasses import replace

    return replace(cfg, estimator="past")


def test_convert_history_keeps_the_newest_intervals_weights(batcher):
    from dataclasses import replace

    cfg = pixel_estimator_cfg(batcher.cfg)
    torch.manual_seed(0)
    four = DynamicWAM(cfg).eval()
    torch.nn.init.normal_(four.action.target_estimator.pixel_mlp[-1].weight, std=0.2)
    eight = stages.convert_history(four, 8).eval()
    two = stages.convert_history(four, 2).eval()
    assert (eight.cfg.history_count, eight.cfg.condition_latent_frames) == (8, 3)
    assert (two.cfg.history_count, two.cfg.condition_latent_frames, two.cfg.condition_pad) == (
        2,
        2,
        2,
    )
    pos = four.action.kinematic.position.detach()  # (K, d), oldest first
    torch.testing.assert_close(eight.action.kinematic.position[4:].detach(), pos)
    torch.testing.assert_close(eight.action.kinematic.position[:4].detach(), pos[:1].expand(4, -1))
    torch.testing.assert_close(two.action.kinematic.position.detach(), pos[2:])
    # the estimator: K 8 reads the 4 newest past frames as before whatever the 4 older ones
    # show; K 2 reads the 2 newest as K 4 did with the 2 oldest grey (zero after centring)
    fh, fw = cfg.frame_size
    cur, past = torch.rand(2, 3, fh, fw), torch.rand(2, 3 * 4, fh, fw)

    def est(model, *frames):
        return model.action.target_estimator(torch.cat(frames, 1))

    want = est(four, cur, past)
    assert want.abs().sum() > 0
    torch.testing.assert_close(est(eight, cur, torch.rand(2, 3 * 4, fh, fw), past), want)
    grey = torch.full((2, 3 * 2, fh, fw), 0.5)
    torch.testing.assert_close(est(two, cur, past[:, 6:]), est(four, cur, grey, past[:, 6:]))
    # there and back: K 4 -> 8 -> 4 is the model it started from
    torch.testing.assert_close(stages.convert_history(eight, 4).state_dict(), four.state_dict())
    # the converted model runs on K 8 inputs: 3 condition latent frames, 8 kinematic tokens
    x, fut, act, _ = batcher.inputs([(0, 5), (1, 9)])
    b = x.batch
    x8 = replace(
        x,
        cond_latents=torch.cat([x.cond_latents, x.cond_latents[:, :, -1:]], dim=2),
        features=torch.cat([x.features, x.features], dim=1),
        interval_valid=torch.cat([x.interval_valid, x.interval_valid], dim=1),
        acceleration_valid=torch.cat([x.acceleration_valid, x.acceleration_valid], dim=1),
        image=torch.rand(b, 3 * 9, fh, fw),
    )
    s = torch.full((b,), 0.5)
    assert torch.isfinite(eight(x8, fut, s, act, s).u_action).all()
    with pytest.raises(ValueError, match="no history"):
        stages.convert_history(DynamicWAM(replace(cfg, variant="static")), 8)


def test_convert_history_keeps_the_descriptor_columns_of_the_newest_intervals(batcher):
    """The full variant's estimator reads the K intervals' descriptors (oldest first) after its
    pixels: K 8 reads the 4 newest as K 4 did whatever the 4 older ones say."""
    from dataclasses import replace

    from dwamlib.model.dynamicwam import kinematic_input

    torch.manual_seed(0)
    four = DynamicWAM(replace(batcher.cfg, estimator="motion")).eval()
    torch.nn.init.normal_(four.action.target_estimator.pixel_mlp[-1].weight, std=0.2)
    eight = stages.convert_history(four, 8).eval()
    fh, fw = four.cfg.frame_size
    cur, flow = torch.rand(2, 3, fh, fw), torch.rand(2, 3 * 4, fh, fw)
    feats, valid = torch.randn(2, 4, 12), torch.ones(2, 4, dtype=torch.bool)
    kin4 = kinematic_input(feats, valid, valid)
    want = four.action.target_estimator(torch.cat([cur, flow], 1), kin4)
    older = kinematic_input(torch.randn(2, 4, 12), valid, valid)
    image8 = torch.cat([cur, torch.rand(2, 3 * 4, fh, fw), flow], 1)
    got = eight.action.target_estimator(image8, torch.cat([older, kin4], 1))
    assert want.abs().sum() > 0
    torch.testing.assert_close(got, want)
