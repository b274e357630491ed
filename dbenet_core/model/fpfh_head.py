"""The learned, rotation-invariant part of a ``dbenet`` descriptor: an MLP on FPFH at several radii.

FPFH histograms depend only on the geometry around a point (distances and angles between normals),
so a function of them is invariant to the cloud's pose by construction. The sparse-convolution
network is not: it must learn invariance from rotated training pairs (why the indoor model carries
this head: docs/MODELS.md). A model whose configuration lists ``fpfh_head_radius_factors``
carries this head: the hand-crafted columns of its fused descriptor
(:func:`dbenet_core.fpfh.fuse_descriptors`) are then the head's output on FPFH at those radii
(:func:`dbenet_core.fpfh.multiscale_fpfh`) instead of the preset's single-radius FPFH.

Input: ``[M, 33 * S]`` Open3D FPFH rows (each 11-bin block sums to 100), S radii; each block is
turned into a unit distribution and square-rooted (the Hellinger map) before the MLP.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

FPFH_BINS = 33


class FpfhHead(nn.Module):
    """``[M, 33 * scales]`` FPFH rows -> ``[M, out_channels]`` unit descriptors (two hidden ReLU layers)."""

    def __init__(self, scales: int, hidden: int, out_channels: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(FPFH_BINS * scales, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, out_channels))

    def forward(self, histograms: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.mlp(torch.sqrt(torch.clamp(histograms / 100.0, min=0.0))), dim=1)


@torch.no_grad()
def describe_histograms(head: FpfhHead, histograms: np.ndarray) -> np.ndarray:
    """The head's ``[M, out_channels]`` float32 unit descriptors of FPFH rows (on the head's device)."""
    parameter = next(head.parameters())
    return head(torch.as_tensor(histograms, dtype=parameter.dtype, device=parameter.device)).float().cpu().numpy()
