"""The DynamicWAM model (paper "World-Action Backbone", appendix "Model Configuration").

- ``ModelConfig`` with the presets ``paper()``, ``tiny()`` and ``teacher_tiny()``;
- ``CausalVideoVAE`` (frozen after Stage 0) and ``WanVAEAdapter`` (diffusers' Wan2.2 VAE);
- ``TextEncoder``: the frozen sentence encoder with an on-disk cache;
- ``DynamicWAM``: video expert (Wan2.2 blocks) + action expert with kinematic tokens, joint
  world-action attention in every layer, flow-matching loss, cached 10-step inference;
- ``parameter_counts``; checkpoints in ``dwamlib.model.checkpoint``.
"""

from dwamlib.model.config import PRESETS, VARIANTS, ModelConfig, VAEConfig
from dwamlib.model.dynamicwam import DynamicWAM, WAMInputs, WAMOutput, parameter_counts
from dwamlib.model.flow_matching import sigma_schedule
from dwamlib.model.rope import rope_split
from dwamlib.model.text import TextEncoder
from dwamlib.model.vae import CausalVideoVAE, WanVAEAdapter

__all__ = [
    "PRESETS",
    "VARIANTS",
    "CausalVideoVAE",
    "DynamicWAM",
    "ModelConfig",
    "TextEncoder",
    "VAEConfig",
    "WAMInputs",
    "WAMOutput",
    "WanVAEAdapter",
    "parameter_counts",
    "rope_split",
    "sigma_schedule",
]
