"""The block-preallocated latent cache behind LatentBatcher."""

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
