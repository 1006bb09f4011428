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


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Each sample of ``images`` (B, ..., H, W; uint8 or float) shifted by up to ``pad`` pixels
    (edge-padded, then cropped; ``shift_crop``), its offset (dy, dx) drawn from ``generator``
    (one (B, 2) draw), the same for every frame of a sample: DrQ's random shift."""
    off = torch.randint(0, 2 * pad + 1, (images.shape[0], 2), generator=generator)
    return shift_crop(images, off[:, 0], off[:, 1], pad)
