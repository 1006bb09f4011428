"""Stage 1: distilling the compact video expert from the larger teacher video model.

Paper appendix "Compact Video Expert and Distillation" (the paper's appendix "Multi-Stage Training
Procedure"): the student (paper: 12
layers) learns ground-truth flow matching, plus hidden-state distillation (student layers
{1, 3, 5, 7, 9, 12} regress PCA-projected (dim 256) activations of teacher layers
{1, 4, 8, 14, 20, 30}) and motion distillation (student layers {6, 8, 10, 12} match the temporal
differences of projected teacher tokens of layers {11, 17, 23, 30}). The paper's student aligns
with 12 of the teacher's 30 layers through the map {1, 2, 4, 6, 8, 11, 14, 17, 20, 23, 26, 30}.
When teacher and student are smaller, every map is scaled proportionally (``scale_layer_map``).
The student's widths differ from the teacher's, so each distilled student layer has a learned
linear adapter into the teacher's PCA space.
"""

from __future__ import annotations

import torch
from torch import nn

PAPER_STUDENT_LAYERS, PAPER_TEACHER_LAYERS = 12, 30
ALIGNMENT_MAP = (1, 2, 4, 6, 8, 11, 14, 17, 20, 23, 26, 30)
HIDDEN_PAIRS = ((1, 1), (3, 4), (5, 8), (7, 14), (9, 20), (12, 30))
MOTION_PAIRS = ((6, 11), (8, 17), (10, 23), (12, 30))


def scale_layer_map(pairs, student_layers: int, teacher_layers: int) -> dict[int, int]:
    """Scale (student, teacher) 1-based layer pairs of the paper's 12/30 depths to others.

    Returns {student layer: teacher layer}; when two pairs land on the same student layer the
    deeper one wins.
    """
    out: dict[int, int] = {}
    for s, t in pairs:
        ss = min(student_layers, max(1, round(s * student_layers / PAPER_STUDENT_LAYERS)))
        tt = min(teacher_layers, max(1, round(t * teacher_layers / PAPER_TEACHER_LAYERS)))
        out[ss] = tt
    return dict(sorted(out.items()))


def alignment_map(student_layers: int, teacher_layers: int) -> dict[int, int]:
    """The paper's 12-of-30 alignment, scaled: student layer i -> teacher layer."""
    pairs = [(i + 1, t) for i, t in enumerate(ALIGNMENT_MAP)]
    return scale_layer_map(pairs, student_layers, teacher_layers)


class PCAProjection(nn.Module):
    """Fixed projection of teacher activations onto their top principal components."""

    def __init__(self, dim: int, components: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("basis", torch.zeros(dim, components))
        self.register_buffer("explained", torch.zeros(components))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> PCAProjection:
        """x (N, dim) teacher tokens."""
        x = x.reshape(-1, x.shape[-1]).double()
        mean = x.mean(0)
        u, s, vh = torch.linalg.svd(x - mean, full_matrices=False)
        k = self.basis.shape[1]
        self.mean.copy_(mean.float())
        self.basis.copy_(vh[:k].T.float())
        var = s.pow(2)
        self.explained.copy_((var[:k] / var.sum()).float())
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) @ self.basis


def temporal_differences(tokens: torch.Tensor, frames: int) -> torch.Tensor:
    """(B, F * n, P) tokens of F latent frames -> (B, F - 1, n, P) differences between frames."""
    b, ln, p = tokens.shape
    t = tokens.view(b, frames, ln // frames, p)
    return t[:, 1:] - t[:, :-1]
