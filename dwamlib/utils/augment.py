"""Image augmentation shared by the reference policies and the target estimator."""

from __future__ import annotations

import torch


def shift_crop(images: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor, pad: int) -> torch.Tensor:
    """Each sample of ``images`` (B, ..., H, W; any dtype) shifted as a crop of its copy padded
    by ``pad`` pixels of edge replication, taken at the offset (``dy``, ``dx``) (B,) each in
    [0, 2 ``pad``]: DrQ's random shift. Replication is a clamp of the indices, so nothing is
    padded and uint8 frames are cropped before they are made float (the same values)."""
    b, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    rows = (dy[:, None] - pad + torch.arange(h)).clamp_(0, h - 1)
    cols = (dx[:, None] - pad + torch.arange(w)).clamp_(0, w - 1)
    flat = images.reshape(b, -1, h, w)
    out = [flat[i].index_select(1, rows[i]).index_select(2, cols[i]) for i in range(b)]
    return torch.stack(out).reshape(images.shape)


# ITU-R 601 luma weights (torchvision's ``rgb_to_grayscale``) and the RGB <-> YIQ matrices
_LUMA = (0.299, 0.587, 0.114)
_RGB_TO_YIQ = ((0.299, 0.587, 0.114), (0.596, -0.274, -0.322), (0.211, -0.523, 0.312))


def colour_jitter(
    images: torch.Tensor, strength: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Photometric augmentation of float frames in [0, 1] (B, 3 F, H, W: F frames of one sample
    stacked along channels, which share one draw, as frames of one scene share its light): a
    brightness, contrast and saturation factor each uniform in [1 - ``strength``, 1 +
    ``strength``] (torchvision's ``ColorJitter`` definitions, applied in that order) and a hue
    rotation uniform in +-``strength`` / 4 of a turn (a rotation of the chroma plane in YIQ),
    clamped to [0, 1] after each step. ``strength`` 0 returns the frames as they are."""
    if strength < 0:
        raise ValueError(f"colour jitter strength must be >= 0, got {strength}")
    if strength == 0:
        return images
    b, c, h, w = images.shape
    if c % 3:
        raise ValueError(f"colour jitter reads RGB frames stacked along channels, got {c} channels")
    x = images.reshape(b, c // 3, 3, h, w)
    u = torch.rand(b, 4, generator=generator).to(x)
    bright, contrast, sat = (1 - strength + 2 * strength * u[:, k] for k in range(3))
    angle = (2 * u[:, 3] - 1) * (strength / 4) * 2 * torch.pi
    luma = torch.tensor(_LUMA).to(x).view(1, 1, 3, 1, 1)

    def gray(v):  # (B, F, 1, H, W)
        return (v * luma).sum(2, keepdim=True)

    x = (x * bright.view(b, 1, 1, 1, 1)).clamp(0, 1)
    mean = gray(x).mean((2, 3, 4), keepdim=True)
    x = ((x - mean) * contrast.view(b, 1, 1, 1, 1) + mean).clamp(0, 1)
    g = gray(x)
    x = ((x - g) * sat.view(b, 1, 1, 1, 1) + g).clamp(0, 1)
    to_yiq = torch.tensor(_RGB_TO_YIQ).to(x)
    cos, sin = angle.cos(), angle.sin()
    rot = torch.zeros(b, 3, 3).to(x)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
    m = torch.linalg.inv(to_yiq) @ rot @ to_yiq  # (B, 3, 3): RGB -> rotated chroma -> RGB
    x = torch.einsum("bij,bfjhw->bfihw", m, x).clamp(0, 1)
    return x.reshape(b, c, h, w)
