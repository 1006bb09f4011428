"""Transformer blocks: Wan2.2's video block, the action-expert block, and joint attention.

Both blocks split their work around the self-attention so that ``joint_attention`` can run one
attention over the concatenated keys and values of both streams (paper "World-Action Backbone":
video and action queries attend to both streams, no mask). The paper's appendix "DynamicWAM Model
Configuration" gives the Wan block:
a learned per-block modulation (1, 6, d) added to the projected timestep embedding and split into
six; self-attention on ``LayerNorm(x) (1 + scale) + shift`` with a gate; text cross-attention on
an affine LayerNorm, ungated; an FFN Linear-GELU(tanh)-Linear with its own shift/scale/gate; q and
k RMS-normalised; 3D RoPE on the video self-attention only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dwamlib.model.rope import apply_rope


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.rms_norm(x, (x.shape[-1],), self.weight.to(x.dtype), self.eps)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Wan's timestep embedding of t in [0, 1000]: (..., dim) as [cos, sin]."""
    half = dim // 2
    freqs = torch.pow(10000.0, -torch.arange(half, dtype=torch.float64, device=t.device) / half)
    args = t.to(torch.float64)[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1).float()


class TimeEmbedding(nn.Module):
    """sinusoid(1000 s) -> Linear -> SiLU -> Linear (e), and SiLU -> Linear(6 d) (the mods)."""

    def __init__(self, dim: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.embed = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.project = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sigma (B, L) -> e (B, L, d), e6 (B, L, 6, d)."""
        freq = sinusoidal_embedding(sigma * 1000.0, self.freq_dim)
        e = self.embed(freq.to(self.embed[0].weight.dtype))
        e6 = self.project(e).unflatten(-1, (6, -1))
        return e, e6


def _heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, _ = x.shape
    return x.view(b, n, heads, -1).transpose(1, 2)  # (B, nh, L, hd)


def _merge(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


@dataclass
class PreAttention:
    """What a block hands to joint attention, and keeps for after it."""

    q: torch.Tensor  # (B, nh, L, hd)
    k: torch.Tensor
    v: torch.Tensor
    mods: tuple[torch.Tensor, ...]  # the six modulation chunks, each (B, L, d)


class _SelfAttentionProjections(nn.Module):
    """q, k, v projections (one fused matrix: the same parameters as three) and the output."""

    def __init__(self, dim: int, attn_dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv_proj = nn.Linear(dim, 3 * attn_dim)
        self.o = nn.Linear(attn_dim, dim)
        self.norm_q = RMSNorm(attn_dim)
        self.norm_k = RMSNorm(attn_dim)

    def qkv(self, x: torch.Tensor, angles: torch.Tensor | None):
        q, k, v = self.qkv_proj(x).chunk(3, dim=-1)
        q = _heads(self.norm_q(q), self.heads)
        k = _heads(self.norm_k(k), self.heads)
        v = _heads(v, self.heads)
        if angles is not None:
            q, k = apply_rope(q, angles), apply_rope(k, angles)
        return q, k, v


class CrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_q, self.norm_k = RMSNorm(dim), RMSNorm(dim)

    def forward(self, x, context, context_mask=None):
        q = _heads(self.norm_q(self.q(x)), self.heads)
        k = _heads(self.norm_k(self.k(context)), self.heads)
        v = _heads(self.v(context), self.heads)
        mask = None if context_mask is None else context_mask[:, None, None, :]
        return self.o(_merge(F.scaled_dot_product_attention(q, k, v, attn_mask=mask)))


class _FFN(nn.Sequential):
    def __init__(self, dim: int, hidden: int):
        super().__init__(
            nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim)
        )


class VideoBlock(nn.Module):
    """Wan2.2's transformer block, with the self-attention opened up for joint attention."""

    def __init__(self, dim: int, ffn: int, heads: int, attn_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.self_attn = _SelfAttentionProjections(dim, attn_dim, heads)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=True)
        self.cross_attn = CrossAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.ffn = _FFN(dim, ffn)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)

    def pre_attention(self, x, e6, angles) -> PreAttention:
        mods = (self.modulation[:, None] + e6).unbind(dim=2)  # six of (B, L, d)
        shift, scale = mods[0], mods[1]
        h = self.norm1(x) * (1 + scale) + shift
        q, k, v = self.self_attn.qkv(h, angles)
        return PreAttention(q, k, v, mods)

    def post_attention(self, x, attn, pre: PreAttention, context, context_mask=None):
        m = pre.mods
        x = x + self.self_attn.o(_merge(attn)) * m[2]
        x = x + self.cross_attn(self.norm3(x), context, context_mask)
        x = x + self.ffn(self.norm2(x) * (1 + m[4]) + m[3]) * m[5]
        return x


class ActionBlock(nn.Module):
    """The action expert's block: the Wan block without text cross-attention.

    Its width d_a is smaller than the video expert's, but its queries, keys and values live in
    the video expert's attention space (heads x head_dim), so both streams share one attention.
    """

    def __init__(self, dim: int, ffn: int, heads: int, attn_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.self_attn = _SelfAttentionProjections(dim, attn_dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.ffn = _FFN(dim, ffn)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)

    def pre_attention(self, x, e6) -> PreAttention:
        mods = (self.modulation[:, None] + e6).unbind(dim=2)
        h = self.norm1(x) * (1 + mods[1]) + mods[0]
        q, k, v = self.self_attn.qkv(h, None)
        return PreAttention(q, k, v, mods)

    def post_attention(self, x, attn, pre: PreAttention):
        m = pre.mods
        x = x + self.self_attn.o(_merge(attn)) * m[2]
        x = x + self.ffn(self.norm2(x) * (1 + m[4]) + m[3]) * m[5]
        return x


def joint_attention(
    video: PreAttention | None,
    action: PreAttention,
    cached_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
):
    """One bidirectional attention over both streams' keys and values.

    With ``video`` given, both streams' queries attend to [video; action] keys and values and
    (video_out, action_out) is returned. With ``cached_kv`` (the video keys and values of an earlier
    full forward) only the action queries are computed: (None, action_out).
    """
    if video is not None:
        k = torch.cat([video.k, action.k], dim=2)
        v = torch.cat([video.v, action.v], dim=2)
        q = torch.cat([video.q, action.q], dim=2)
        out = F.scaled_dot_product_attention(q, k, v)
        n = video.q.shape[2]
        return out[:, :, :n], out[:, :, n:]
    if cached_kv is None:
        raise ValueError("joint_attention needs the video stream or its cached keys and values")
    k = torch.cat([cached_kv[0], action.k], dim=2)
    v = torch.cat([cached_kv[1], action.v], dim=2)
    return None, F.scaled_dot_product_attention(action.q, k, v)


def attention_probabilities(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) for attention maps: (B, nh, Lq, Lk)."""
    return torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
