"""The learned, rotation-invariant part of a ``dbenet`` descriptor: an MLP on FPFH at several radii.

FPFH histograms depend only on the geometry around a point (distances and angles between normals),
so a function of them is invariant to the cloud's pose by construction. The sparse-convolution
network is not: it must learn invariance from rotated training pairs (why the indoor model carries
this head: docs/MODELS.md). A model whose configuration lists ``fpfh_head_radius_factors``
carries this head: the hand-crafted columns of its fused descriptor
(:func:`dbenet_core.features.fuse_descriptors`) are then the head's output on FPFH at those radii
instead of the preset's single-radius FPFH.

Input: ``[M, 33 * S]`` Open3D FPFH rows (each 11-bin block sums to 100), S radii; each block is
turned into a unit distribution and square-rooted (the Hellinger map) before the MLP.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

FPFH_BINS = 33
# The head's input is fixed by what it was trained on, so these stay here and do not follow a
# preset's DescriptorConfig (whose defaults, 5 / 2 voxels and 30 normal neighbours, they equal): a
# user who changes the preset's FPFH radii must not silently change a trained head's input.
BASE_RADIUS_VOXELS = 5.0
NORMAL_RADIUS_VOXELS = 2.0
NORMAL_MAX_NN = 30


class FpfhHead(nn.Module):
    """``[M, 33 * scales]`` FPFH rows -> ``[M, out_channels]`` unit descriptors (two hidden ReLU layers)."""

    def __init__(self, scales: int, hidden: int, out_channels: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(FPFH_BINS * scales, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, out_channels))

    def forward(self, histograms: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.mlp(torch.sqrt(torch.clamp(histograms / 100.0, min=0.0))), dim=1)


def multiscale_fpfh(keypoints: np.ndarray, voxel_size: float, radius_factors: list[float], max_nn: list[int],
                    viewpoint: np.ndarray) -> np.ndarray:
    """``[M, 33 * S]`` float32 FPFH at ``keypoints`` (metres), one block per radius ``radius_factors``
    x ``voxel_size`` with its neighbour cap. A radius of f voxels is computed on the keypoints
    subsampled at ``f / 5`` voxels (the presets' FPFH radius is 5 voxels), normals of radius 2
    such voxels facing ``viewpoint``, and read at each keypoint from its nearest support point: the
    neighbourhood count, and the cost, stay those of the 5-voxel radius at every scale."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from dbenet_core.geometry import estimate_normals, to_open3d

    blocks = []
    for factor, limit in zip(radius_factors, max_nn):
        support_voxel = voxel_size * max(factor / BASE_RADIUS_VOXELS, 1.0)
        support = to_open3d(keypoints) if factor <= BASE_RADIUS_VOXELS else to_open3d(keypoints).voxel_down_sample(support_voxel)
        estimate_normals(support, NORMAL_RADIUS_VOXELS * support_voxel, NORMAL_MAX_NN, viewpoint)
        features = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
            support, o3d.geometry.KDTreeSearchParamHybrid(radius=factor * voxel_size, max_nn=limit)).data).T
        if factor > BASE_RADIUS_VOXELS:
            features = features[cKDTree(np.asarray(support.points)).query(keypoints, k=1)[1]]
        blocks.append(features)
    return np.concatenate(blocks, axis=1).astype(np.float32)


@torch.no_grad()
def describe_histograms(head: FpfhHead, histograms: np.ndarray) -> np.ndarray:
    """The head's ``[M, out_channels]`` float32 unit descriptors of FPFH rows (on the head's device)."""
    parameter = next(head.parameters())
    return head(torch.as_tensor(histograms, dtype=parameter.dtype, device=parameter.device)).float().cpu().numpy()
