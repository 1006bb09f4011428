"""The block-preallocated latent cache behind LatentBatcher."""

import json

import pytest
import torch

from dwamlib.train.data import LatentStore


def test_store_returns_exact_copies_across_blocks():
    store = LatentStore(block=3)
    g = torch.Generator().manual_seed(0)
    ref = {}
    for i in range(10):  # four blocks of the first shape
        z = torch.randn(4, 2, 5, 5, generator=g)
        ref[("cond", i)] = z.clone()
        store.put(("cond", i), z)
        z.zero_()  # the store holds a copy, not the caller's tensor
    w = torch.randn(4, 1, 5, 5, generator=g)  # a second shape gets its own blocks
    store.put(("future", 0), w)
    assert len(store) == 11
    for k, v in ref.items():
        assert torch.equal(store.get(k), v)
    assert torch.equal(store.get(("future", 0)), w)
    # 4 blocks x 3 slots of 200 floats + 1 block x 3 slots of 100 floats
    assert store.nbytes() == (4 * 3 * 200 + 3 * 100) * 4


def test_store_rejects_duplicates_and_bad_block():
    store = LatentStore(block=2)
    store.put("a", torch.zeros(3))
    with pytest.raises(KeyError, match="already stored"):
        store.put("a", torch.ones(3))
    with pytest.raises(ValueError, match="block"):
        LatentStore(block=0)


def test_fixed_windows_bound_the_cache_of_a_long_run(batcher):
    """resample_windows=False: after one epoch every window is cached and the store stops
    growing; resampled windows keep adding new ones."""
    from dwamlib.train.data import LatentBatcher

    fixed = LatentBatcher(
        batcher.ds, batcher.vae, batcher.cfg, windows_per_episode=2, resample_windows=False
    )
    per_epoch = fixed.stream.per_epoch
    assert per_epoch == 2 * len(batcher.ds)
    sizes = []
    for step in range(3 * per_epoch // 4):
        fixed.step_inputs(step, 4, variant="static")
        sizes.append(len(fixed.latents))
    assert sizes[-1] == sizes[per_epoch // 4 - 1] == 2 * per_epoch  # condition + future per window
    free = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, windows_per_episode=2)
    for step in range(3 * per_epoch // 4):
        free.step_inputs(step, 4, variant="static")
    assert len(free.latents) > sizes[-1]


def test_store_round_trips_through_a_file(tmp_path):
    store = LatentStore(block=2)
    want = {}
    for i in range(5):
        key = ("cond", "flow", i, 3 * i) if i % 2 else ("future", i, i)
        z = torch.randn(4, 1 + i % 2, 2, 2)
        store.put(key, z)
        want[key] = z
    path = store.save(tmp_path / "c.safetensors", {"windows": 5})
    back, meta = LatentStore.load(path)
    assert meta == {"windows": 5} and len(back) == 5
    assert store.keys() == list(want) and sorted(back.keys(), key=str) == sorted(want, key=str)
    for key, z in want.items():
        assert torch.equal(back.get(key), z)
    (tmp_path / "bad.safetensors").write_bytes(b"not a cache")
    with pytest.raises(ValueError, match="not a readable latent cache"):
        LatentStore.load(tmp_path / "bad.safetensors")


def test_a_saved_cache_skips_the_vae_and_gives_the_same_batches(batcher, tmp_path, monkeypatch):
    from dwamlib.train.data import LatentBatcher

    first = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, cache_dir=tmp_path)
    x1, f1, a1, _ = first.step_inputs(0, 4)
    path = first.save_cache()
    assert path.exists() and path.parent == tmp_path

    def no_vae(*a, **kw):
        raise AssertionError("the frozen VAE ran although its latents were cached")

    second = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, cache_dir=tmp_path)
    monkeypatch.setattr(second.vae, "encode", no_vae)
    x2, f2, a2, _ = second.step_inputs(0, 4)
    assert torch.equal(x1.cond_latents, x2.cond_latents) and torch.equal(f1, f2)
    assert torch.equal(a1, a2)
    # another layout is another cache: it does not read these latents
    other = LatentBatcher(
        batcher.ds, batcher.vae, batcher.cfg.with_views(("head", "side")), cache_dir=tmp_path
    )
    assert len(other.latents) == 0 and other.cache_path != path


def test_a_batcher_past_the_start_hold_draws_no_window_inside_it(batcher):
    from dwamlib.train.data import LatentBatcher

    late = LatentBatcher(
        batcher.ds,
        batcher.vae,
        batcher.cfg,
        windows_per_episode=3,
        resample_windows=False,
        first_step=8,
    )
    items = late.stream.global_items(0, late.stream.per_epoch)
    assert len(items) == 3 * len(batcher.ds)
    assert min(s for _, s in items) >= 8
    x, _, actions, mask = late.inputs(items[:2])
    assert actions.shape[0] == 2 and mask.any()


def test_precompute_encodes_every_fixed_window_once_in_batches(batcher, tmp_path, monkeypatch):
    """The fixed windows' latents in batched VAE calls equal the window-by-window ones (to
    float error), are saved, and a later batcher encodes nothing."""
    from dwamlib.train.data import LatentBatcher

    kw = dict(windows_per_episode=2, resample_windows=False, cache_dir=tmp_path)
    first = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, **kw)
    calls = []
    encode = first.vae.encode
    monkeypatch.setattr(first.vae, "encode", lambda v: calls.append(len(v)) or encode(v))
    n = first.precompute(batch=8, progress=False)
    items = first.stream.global_items(0, first.stream.per_epoch)
    assert n == len(set(items)) and max(calls) > 1 and first.cache_path.exists()
    one = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, windows_per_episode=2,
                        resample_windows=False)  # fmt: skip
    x1, f1, _, _ = one.inputs(items[:1])
    x2, f2, _, _ = first.inputs(items[:1])
    torch.testing.assert_close(x2.cond_latents, x1.cond_latents, atol=1e-5, rtol=0)
    torch.testing.assert_close(f2, f1, atol=1e-5, rtol=0)
    again = LatentBatcher(batcher.ds, batcher.vae, batcher.cfg, **kw)
    assert again.precompute(progress=False) == 0


def _encode_all(b) -> list:
    items = b.stream.global_items(0, b.stream.per_epoch)
    b.inputs(items)
    return items


def test_a_merge_reads_the_latents_of_the_episodes_it_shares(batcher, tmp_path, monkeypatch):
    """The cache is keyed by episode digest: a dataset that links another's episodes (here all
    but the last, so another fingerprint) reads their latents from the other's cache file, and
    draws the same fixed windows for them; a file keyed by index (written before) is read
    under the digests of its own dataset."""
    from dwamlib.dataset import DemoDataset
    from dwamlib.dataset.collect import link_episodes
    from dwamlib.train.data import LatentBatcher, LatentStore

    kw = dict(windows_per_episode=2, resample_windows=False, cache_dir=tmp_path / "cache")
    ds = batcher.ds
    first = LatentBatcher(ds, batcher.vae, batcher.cfg, **kw)
    items = _encode_all(first)
    first.save_cache()
    merge = tmp_path / "merge"
    manifest = dict(ds.manifest, episodes=ds.manifest["episodes"][:-1])
    link_episodes(ds.root, merge, manifest)
    (merge / "manifest.json").write_text(json.dumps(manifest))
    (merge / "descriptor_stats.json").write_bytes((ds.root / "descriptor_stats.json").read_bytes())
    shared = DemoDataset(merge)
    assert shared.fingerprint() != ds.fingerprint() and len(shared) == len(ds) - 1
    assert shared.episode_digests() == ds.episode_digests()[: len(shared)]

    def no_vae(*a, **kw):
        raise AssertionError("the frozen VAE ran although its latents were cached")

    second = LatentBatcher(shared, batcher.vae, batcher.cfg, **kw)
    assert second.cache_path != first.cache_path
    assert second.reused == 2 * 2 * len(shared)  # condition + future latents per window
    monkeypatch.setattr(second.vae, "encode", no_vae)
    mine = _encode_all(second)
    assert sorted(mine) == sorted(i for i in items if i[0] < len(shared))
    x2, f2, _, _ = second.inputs(mine[:3])
    x1, f1, _, _ = first.inputs(mine[:3])
    assert torch.equal(x1.cond_latents, x2.cond_latents) and torch.equal(f1, f2)
    # a file of the earlier kind: keyed by episode index
    old = LatentStore()
    digests = ds.episode_digests()
    for key in first.latents.keys():
        i = 2 if key[0] == "cond" else 1
        old.put((*key[:i], digests.index(key[i]), *key[i + 1 :]), first.latents.get(key))
    old.save(first.cache_path, {"windows": len(old)})
    again = LatentBatcher(ds, batcher.vae, batcher.cfg, **kw)
    assert len(again.latents) == len(first.latents) and again.reused == 0
    assert set(again.latents.keys()) == set(first.latents.keys())
    monkeypatch.setattr(again.vae, "encode", no_vae)
    x3, f3, _, _ = again.inputs(mine[:3])
    assert torch.equal(x1.cond_latents, x3.cond_latents) and torch.equal(f1, f3)
