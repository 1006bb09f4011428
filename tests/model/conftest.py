import numpy as np
import pytest
import torch

from dwamlib.model import DynamicWAM, ModelConfig, WAMInputs


def random_inputs(cfg: ModelConfig, b: int = 2, seed: int = 0) -> WAMInputs:
    g = torch.Generator().manual_seed(seed)
    fc = cfg.condition_latent_frames if cfg.uses_flow else 1
    iv = torch.tensor([[False] + [True] * (cfg.history_count - 1)] * b)
    av = torch.tensor([[False, False] + [True] * (cfg.history_count - 2)] * b)
    mask = torch.ones(b, cfg.text_tokens, dtype=torch.bool)
    mask[:, cfg.text_tokens // 2 :] = False
    return WAMInputs(
        torch.randn(b, cfg.latent_channels, fc, *cfg.latent_grid, generator=g),
        torch.randn(b, cfg.text_tokens, cfg.text_dim, generator=g),
        mask,
        torch.randn(b, cfg.state_size, generator=g),
        torch.randn(b, cfg.history_count, cfg.descriptor_size, generator=g),
        iv,
        av,
    )


def untrained_but_alive(cfg: ModelConfig, seed: int = 0) -> DynamicWAM:
    """A model whose zero-initialised heads are randomised, so outputs depend on the inputs."""
    torch.manual_seed(seed)
    m = DynamicWAM(cfg).eval()
    for head in (m.video.head, m.action.head):
        torch.nn.init.normal_(head.weight, std=0.2)
    return m


@pytest.fixture
def rng():
    return np.random.default_rng(0)
