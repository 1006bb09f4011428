"""A small dataset, VAE and batcher shared by the training tests."""

import os

import pytest
import torch

from dwamlib.dataset import CollectConfig, DemoDataset, collect
from dwamlib.model import CausalVideoVAE, ModelConfig, VAEConfig
from dwamlib.train.data import LatentBatcher


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_demos")
    collect(
        ["line_cube", "tt_cube"],
        2,
        root,
        cfg=CollectConfig(image_size=(64, 64)),
        workers=1,
        progress=False,
    )
    return root


@pytest.fixture(scope="session")
def text_cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("text_cache")
    os.environ["DWAM_CACHE"] = str(path)
    return path


@pytest.fixture(scope="session")
def batcher(demo_root, text_cache):
    torch.manual_seed(0)
    vae = CausalVideoVAE(VAEConfig()).freeze()
    return LatentBatcher(DemoDataset(demo_root), vae, ModelConfig.tiny())
