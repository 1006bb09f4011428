"""The networks of the reference policies: an MLP on state vectors and a small image encoder
with spatial-softmax keypoints (robomimic / diffusion policy style)."""

from __future__ import annotations

import torch
from torch import nn


class ChunkMLP(nn.Module):
    """(B, D) -> (B, H, A): a chunk of normalised actions from a feature vector."""

    def __init__(self, inputs: int, horizon: int, action: int, width: int = 512, depth: int = 3):
        super().__init__()
        layers, d = [], inputs
        for _ in range(depth):
            layers += [nn.Linear(d, width), nn.GELU()]
            d = width
        layers.append(nn.Linear(d, horizon * action))
        self.net = nn.Sequential(*layers)
        self.horizon, self.action = horizon, action

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).view(-1, self.horizon, self.action)


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) -> (B, 2C): the expected (x, y) in [-1, 1] of each channel's softmax."""

    def __init__(self, temperature: float = 1.0):
        super().__init__()
        self.log_temperature = nn.Parameter(torch.tensor(float(temperature)).log())

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        b, c, h, w = f.shape
        p = torch.softmax(f.flatten(2) / self.log_temperature.exp(), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=f.device, dtype=f.dtype)
        xs = torch.linspace(-1, 1, w, device=f.device, dtype=f.dtype)
        x = (p.sum(2) * xs).sum(-1)  # (B, C)
        y = (p.sum(3) * ys).sum(-1)
        return torch.cat([x, y], dim=1)


class KeypointEncoder(nn.Module):
    """Frames (B, F, 3, H, W) in [0, 1] stacked on channels -> keypoints (B, 2 K)."""

    def __init__(self, frames: int = 2, keypoints: int = 32, width: int = 64):
        super().__init__()
        c = 3 * frames
        self.conv = nn.Sequential(
            nn.Conv2d(c, 32, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(32, width, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(width, keypoints, 1),
        )
        self.softmax = SpatialSoftmax()
        self.out = 2 * keypoints

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        b, f, c, h, w = frames.shape
        return self.softmax(self.conv(frames.reshape(b, f * c, h, w) * 2 - 1))
