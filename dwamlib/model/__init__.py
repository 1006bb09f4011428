"""The DynamicWAM model (paper "World-Action Backbone", appendix "Model Configuration").

- ``ModelConfig`` with the presets ``paper()``, ``tiny()`` and ``teacher_tiny()``;
- ``CausalVideoVAE`` (frozen after Stage 0) and ``WanVAEAdapter`` (diffusers' Wan2.2 VAE);
- ``TextEncoder``: the frozen sentence encoder with an on-disk cache;
- ``ObservationEncoder`` and ``WAMInputs``: the one observation -> model-input path;
- ``DynamicWAM``: video expert (Wan2.2 blocks) + action expert with kinematic tokens, joint
  world-action attention in every layer, flow-matching loss;
- ``dwamlib.model.sampling``: cached 10-step inference (``predict``, ``sample``, ``ActionField``);
- ``parameter_counts``; checkpoints in ``dwamlib.model.checkpoint``.
"""

from dwamlib.model.config import PRESETS, VARIANTS, ModelConfig, VAEConfig
from dwamlib.model.dynamicwam import DynamicWAM, WAMOutput, parameter_counts
from dwamlib.model.flow_matching import sigma_schedule
from dwamlib.model.inputs import ObservationEncoder, WAMInputs
from dwamlib.model.rope import rope_split
from dwamlib.model.text import TextEncoder
from dwamlib.model.vae import CausalVideoVAE, WanVAEAdapter

__all__ = [
    "PRESETS",
    "VARIANTS",
    "CausalVideoVAE",
    "DynamicWAM",
    "ModelConfig",
    "ObservationEncoder",
    "TextEncoder",
    "VAEConfig",
    "WAMInputs",
    "WAMOutput",
    "WanVAEAdapter",
    "parameter_counts",
    "rope_split",
    "sigma_schedule",
]
