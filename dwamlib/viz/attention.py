"""Where the kinematic tokens look: their attention onto the condition frames (the paper's Sections
4-5 and appendix "Evaluation Details").

The paper visualises the attention of its motion (kinematic) tokens onto the condition frames.
``kinematic_attention`` recomputes ``softmax(Q_kin K_cond^T / sqrt(d))`` from the projected
queries and keys of one joint forward (``DynamicWAM.forward(..., return_qk=True)``) at
sigma = 0.15 for both streams, averaged over heads, over the K kinematic tokens and over the late
layers: one map per condition latent frame on the latent token grid. ``upsample`` brings a map to
an image's size (nearest), ``flow_magnitude`` is what it is compared with (the HSV value of the
newest history-flow rendering, i.e. its speed).
"""

from __future__ import annotations

import numpy as np
import torch

from dwamlib.model.blocks import attention_probabilities
from dwamlib.model.flow_matching import add_noise


@torch.no_grad()
def kinematic_attention(
    policy,
    images,
    state: np.ndarray,
    motion,
    instruction: str,
    *,
    sigma: float = 0.15,
    layers=None,
    seed: int = 0,
) -> np.ndarray:
    """Attention of the kinematic tokens onto the condition tokens, (Fc, h', w') summing to 1
    over all condition tokens. ``images``: the head frame (H, W, 3) uint8, or a camera -> frame
    dict (a multi-view policy). ``layers`` default: the late half of the action expert."""
    cfg = policy.cfg
    if not cfg.uses_kinematic_tokens:
        raise ValueError(
            f"the {cfg.variant} variant has no kinematic tokens: use full or kinematic_only"
        )
    x = policy.encoder.observation(images, state, motion, instruction)
    g = torch.Generator().manual_seed(seed)
    s = torch.tensor([sigma])
    shape = (1, cfg.latent_channels, cfg.future_latent_frames, *cfg.latent_grid)
    future = add_noise(torch.zeros(shape), torch.randn(shape, generator=g), s)
    actions = torch.randn(1, cfg.chunk, cfg.action_size, generator=g) * sigma
    out = policy.model(x, future, s, actions, s, return_qk=True)
    n_cond = cfg.condition_latent_frames * cfg.tokens_per_latent_frame
    kin = slice(1 + cfg.chunk, 1 + cfg.chunk + cfg.history_count)  # state, H actions, K kin.
    layers = range(cfg.action_layers // 2, cfg.action_layers) if layers is None else layers
    maps = []
    for i in layers:
        q, k = out.qk[i]  # (1, nh, La, hd), (1, nh, Lv, hd)
        p = attention_probabilities(q[:, :, kin], k[:, :, :n_cond])  # (1, nh, K, n_cond)
        maps.append(p.mean(dim=(1, 2))[0])  # (n_cond,)
    a = torch.stack(maps).mean(0)
    a = a / a.sum()
    ph, pw = cfg.patch[1:]
    grid = (cfg.latent_grid[0] // ph, cfg.latent_grid[1] // pw)
    return a.reshape(cfg.condition_latent_frames, *grid).numpy()


def upsample(att: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A map (h', w') scaled to its maximum and repeated to ``size`` (nearest)."""
    reps = (size[0] // att.shape[0], size[1] // att.shape[1])
    if reps[0] * att.shape[0] != size[0] or reps[1] * att.shape[1] != size[1]:
        raise ValueError(f"{size} is not a multiple of the map's {att.shape}")
    return np.kron(att / att.max(), np.ones(reps))


def flow_magnitude(motion) -> np.ndarray:
    """The newest history-flow rendering's HSV value (its speed) in [0, 1], (h, w)."""
    return motion.flow_rgb[-1].astype(float).max(-1) / 255.0
