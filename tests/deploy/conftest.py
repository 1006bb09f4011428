import numpy as np
import pytest
import torch

from dwamlib.model.config import ModelConfig
from dwamlib.model.dynamicwam import DynamicWAM
from dwamlib.model.inputs import Normalizer
from dwamlib.model.vae import CausalVideoVAE
from dwamlib.motion import DescriptorStats
from dwamlib.policy import Policy
from dwamlib.sim.robot import HOME_Q


def home_policy(seed=0, head_std=0.1, action_std=0.02):
    """An untrained tiny policy whose actions stay near the home pose (normalisation centred
    there), so that a run exercises the runtime without throwing the arm around."""
    torch.manual_seed(seed)
    cfg = ModelConfig.tiny(variant="full")
    model = DynamicWAM(cfg)
    torch.nn.init.normal_(model.action.head.weight, std=head_std)
    mean = np.concatenate([HOME_Q, [1.0]])
    return Policy(
        model,
        CausalVideoVAE(cfg.vae),
        descriptor_stats=DescriptorStats(np.zeros(12), np.ones(12)),
        state_norm=Normalizer(mean, np.ones(8) * 0.5),
        action_norm=Normalizer(mean, np.ones(8) * action_std),
    )


@pytest.fixture(scope="module")
def policy():
    return home_policy()
