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


def test_a_widened_action_ffn_acts_as_before_and_then_learns(batcher):
    widen_action_ffn = stages.widen_action_ffn
    torch.manual_seed(0)
    base = DynamicWAM(batcher.cfg).eval()
    torch.nn.init.normal_(base.action.head.weight, std=0.2)  # a head that is not silent
    wide = widen_action_ffn(base, 4 * batcher.cfg.action_ffn).eval()
    assert wide.cfg.action_ffn == 4 * batcher.cfg.action_ffn
    assert wide.action.blocks[0].ffn[0].out_features == 4 * batcher.cfg.action_ffn
    x, fut, act, mask = batcher.inputs([(0, 5), (1, 9)])
    s = torch.full((2,), 0.5)
    torch.testing.assert_close(wide(x, fut, s, act, s).u_action, base(x, fut, s, act, s).u_action)
    torch.testing.assert_close(wide.video.state_dict(), base.video.state_dict())
    # the new units start silent but not dead: one step of the action loss moves their outputs
    wide.train()
    out = wide.loss(x, fut, act, mask, lambda_v=0.0, generator=torch.Generator().manual_seed(0))
    out["loss"].backward()
    old = batcher.cfg.action_ffn
    assert wide.action.blocks[0].ffn[2].weight.grad[:, old:].abs().sum() > 0
    with pytest.raises(ValueError, match="narrower"):
        widen_action_ffn(base, old // 2)


def test_the_direct_path_fitted_alone_learns_the_chunks_and_nothing_else(batcher):
    from dataclasses import replace

    cfg = replace(batcher.cfg, aux_target_size=6, aux_target_mode="token")
    torch.manual_seed(0)
    model = stages.add_direct_path(DynamicWAM(cfg), 64)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rep = stages.fit_direct_path(model, batcher, steps=150, batch=32, lr=3e-3, progress=False)
    assert rep["windows"] == batcher.stream.per_epoch
    assert rep["train_mse"][1] < 0.5 * rep["train_mse"][0]  # from zero to the chunks
    after = model.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(k.startswith("action.direct.") for k in changed)
    with pytest.raises(ValueError, match="no direct path"):
        stages.fit_direct_path(DynamicWAM(cfg), batcher, steps=1)


def pixel_estimator_cfg(cfg):
    """``cfg`` with L18's target estimator: a token from the pixels and the K past head frames."""
    from dataclasses import replace

    return replace(
        cfg,
        aux_target_size=6,
        aux_target_mode="token",
        aux_target_latents=False,
        aux_target_pixels=True,
        aux_target_past=True,
    )


def test_convert_variant_carries_the_trunk_and_drops_what_the_variant_lacks(batcher):
    cfg = pixel_estimator_cfg(batcher.cfg)
    torch.manual_seed(0)
    full = DynamicWAM(cfg).eval()
    torch.nn.init.normal_(full.action.target_estimator.pixel_mlp[-1].weight, std=0.2)
    static = stages.convert_variant(full, "static").eval()
    assert static.cfg.variant == "static" and not static.cfg.aux_target_past
    assert static.action.kinematic is None
    torch.testing.assert_close(static.video.state_dict(), full.video.state_dict())
    # the static estimator on the current frame = the full one with grey (zero after centring)
    # past frames: the past channels were cut, nothing else
    fh, fw = cfg.frame_size
    cur = torch.rand(2, 3, fh, fw)
    past = torch.full((2, 3 * cfg.history_count, fh, fw), 0.5)
    state = torch.randn(2, cfg.state_size)
    lat = torch.zeros(2, cfg.latent_channels, 1, *cfg.latent_grid)
    want = full.action.target_estimator(lat, None, state, torch.cat([cur, past], 1))
    got = static.action.target_estimator(lat, None, state, cur)
    assert want.abs().sum() > 0
    torch.testing.assert_close(got, want)
    # kinematic_only keeps every weight; a module the model lacks is refused
    kin = stages.convert_variant(full, "kinematic_only")
    torch.testing.assert_close(kin.state_dict(), full.state_dict())
    # past=False: a variant with history whose estimator no longer reads the past frames
    blind = stages.convert_variant(full, "full", past=False).eval()
    assert blind.cfg.uses_flow and not blind.cfg.aux_target_past
    assert blind.action.kinematic is not None
    lat_h = torch.zeros(2, cfg.latent_channels, cfg.condition_latent_frames, *cfg.latent_grid)
    torch.testing.assert_close(blind.action.target_estimator(lat_h, None, state, cur), want)
    with pytest.raises(ValueError, match="past"):
        stages.convert_variant(full, "static", past=True)
    with pytest.raises(ValueError, match="kinematic"):
        stages.convert_variant(static, "full")
    # the latent branch fixes the number of condition latent frames: refused across history,
    # but a model with no estimator at all converts whatever its aux_target_latents flag says
    from dataclasses import replace

    with pytest.raises(ValueError, match="latent branch"):
        stages.convert_variant(DynamicWAM(replace(cfg, aux_target_latents=True)), "static")
    bare = replace(
        cfg,
        aux_target_size=0,
        aux_target_latents=True,
        aux_target_pixels=False,
        aux_target_past=False,
    )
    assert bare.aux_target_latents and not bare.estimator_reads_latents
    assert stages.convert_variant(DynamicWAM(bare), "static").cfg.variant == "static"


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
    state = torch.randn(2, cfg.state_size)
    lat = torch.zeros(2, cfg.latent_channels, 1, *cfg.latent_grid)

    def est(model, *frames):
        return model.action.target_estimator(lat, None, state, torch.cat(frames, 1))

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
        stages.convert_history(stages.convert_variant(four, "static"), 8)
    with pytest.raises(ValueError, match="latent branch"):
        stages.convert_history(DynamicWAM(replace(cfg, aux_target_latents=True)), 8)


def test_a_gripper_weight_travels_with_the_policy_and_a_bad_one_is_refused(batcher, tmp_path):
    from dwamlib.policy import Policy

    def run(name, weight):
        kw = dict(variant="full", stage=2, model=fresh_model(), gripper_weight=weight)
        stages.train_policy(batcher, tmp_path / name, tc(2), **kw)

    with pytest.raises(ValueError, match="gripper_weight"):
        run("bad", 0.0)
    assert not (tmp_path / "bad").exists()  # refused before any work
    run("g", 4.0)
    assert Policy.load(tmp_path / "g" / "policy").meta["gripper_weight"] == 4.0
