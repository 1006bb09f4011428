"""3D rotary position embedding of the video expert (Wan2.2's split of the head dimension).

The head dimension d is split into a temporal part ``d - 4 (d // 6)`` and two spatial parts of
``2 (d // 6)`` each (44 / 42 / 42 for d = 128). Each part rotates consecutive pairs of channels by
angles ``position * theta^(-2i / n)`` of its own axis, with integer grid positions.
"""

from __future__ import annotations

import torch


def rope_split(head_dim: int) -> tuple[int, int, int]:
    """(t, h, w) channel counts of the 3D RoPE for one head."""
    s = head_dim // 6
    return head_dim - 4 * s, 2 * s, 2 * s


def _axis_angles(pos: torch.Tensor, n: int, theta: float) -> torch.Tensor:
    freqs = 1.0 / theta ** (torch.arange(0, n, 2, dtype=torch.float64) / n)
    return pos.to(torch.float64)[:, None] * freqs[None]  # (L, n / 2)


def rope_angles(
    grid: tuple[int, int, int], head_dim: int, theta: float = 10000.0, t_offset: int = 0
) -> torch.Tensor:
    """Rotation angles of a (T, H, W) token grid, flattened t-major: (T * H * W, head_dim / 2)."""
    t, h, w = grid
    dt, dh, dw = rope_split(head_dim)
    tt, hh, ww = torch.meshgrid(
        torch.arange(t) + t_offset, torch.arange(h), torch.arange(w), indexing="ij"
    )
    return torch.cat(
        [
            _axis_angles(tt.reshape(-1), dt, theta),
            _axis_angles(hh.reshape(-1), dh, theta),
            _axis_angles(ww.reshape(-1), dw, theta),
        ],
        dim=1,
    )


def apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate (B, heads, L, head_dim) by (L, head_dim / 2) angles (pairs of channels)."""
    cos = torch.cos(angles).to(x.dtype)
    sin = torch.sin(angles).to(x.dtype)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return out.flatten(-2)
