"""FPFH: every computation of Open3D's 33-bin histograms in the pipeline, and the fused descriptor.

- :func:`fpfh_at`: FPFH at the preset's radii (the ``fpfh`` descriptor, and the hand-crafted
  columns of a ``dbenet`` descriptor whose model has no FPFH head);
- :func:`multiscale_fpfh`: FPFH at several radii, the input of a model's learned FPFH head
  (:mod:`dbenet_core.model.fpfh_head`); :func:`fragment_histograms` describes a whole fragment so,
  for the head's training;
- :func:`invariant_part`: the hand-crafted columns of a ``dbenet`` descriptor (the head's output,
  or plain FPFH);
- :func:`fuse_descriptors` (:func:`fpfh_part`, :func:`network_scale`): the fused descriptor
  ``[w * FPFH / |FPFH|, sqrt(1 - w^2) * network]``.

Radii are multiples of the voxel size; points and viewpoints in metres, in the cloud's frame.
"""

from __future__ import annotations

import numpy as np

from dbenet_core.config import RegistrationConfig, ViewpointMode
from dbenet_core.pointcloud import estimate_normals, estimate_viewpoint, to_open3d, voxel_downsample

# A learned head's input is fixed by what it was trained on, so these stay here and do not follow a
# preset's DescriptorConfig (whose defaults, 5 / 2 voxels and 30 normal neighbours, they equal): a
# user who changes the preset's FPFH radii must not silently change a trained head's input.
BASE_RADIUS_VOXELS = 5.0
NORMAL_RADIUS_VOXELS = 2.0
NORMAL_MAX_NN = 30


def fpfh_at(cloud, config: RegistrationConfig, viewpoint: np.ndarray) -> np.ndarray:
    """33-d FPFH ``[M, 33]`` float64 of every point of an Open3D ``cloud`` (normals estimated in
    place, facing ``viewpoint``); normal / feature radii are the config factors x voxel (m)."""
    import open3d as o3d

    voxel = config.voxel_size
    options = config.descriptor
    estimate_normals(cloud, options.fpfh_normal_radius_factor * voxel, options.fpfh_max_nn_normal, viewpoint)
    search = o3d.geometry.KDTreeSearchParamHybrid(
        radius=options.fpfh_feature_radius_factor * voxel, max_nn=options.fpfh_max_nn_feature
    )
    return np.asarray(o3d.pipelines.registration.compute_fpfh_feature(cloud, search).data).T


def multiscale_fpfh(keypoints: np.ndarray, voxel_size: float, radius_factors: list[float], max_nn: list[int],
                    viewpoint: np.ndarray) -> np.ndarray:
    """``[M, 33 * S]`` float32 FPFH at ``keypoints`` (metres), one block per radius ``radius_factors``
    x ``voxel_size`` with its neighbour cap. A radius of f voxels is computed on the keypoints
    subsampled at ``f / 5`` voxels (the presets' FPFH radius is 5 voxels), normals of radius 2
    such voxels facing ``viewpoint``, and read at each keypoint from its nearest support point: the
    neighbourhood count, and the cost, stay those of the 5-voxel radius at every scale."""
    import open3d as o3d
    from scipy.spatial import cKDTree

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


def fragment_histograms(points: np.ndarray, voxel_size: float, radius_factors: list[float], max_nn: list[int],
                        viewpoint: ViewpointMode, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints ``[M, 3]`` (voxel centroids, metres) and FPFH rows ``[M, 33 * S]``
    (:func:`multiscale_fpfh`) of a fragment, normals facing :func:`~dbenet_core.pointcloud.estimate_viewpoint`
    (``seed``) or the frame origin (``viewpoint``), as :func:`invariant_part` makes them."""
    facing = estimate_viewpoint(points, voxel_size, seed) if viewpoint == "estimate" else np.zeros(3)
    keypoints = np.asarray(voxel_downsample(points, voxel_size).points)
    return keypoints.astype(np.float32), multiscale_fpfh(keypoints, voxel_size, radius_factors, max_nn, facing)


def invariant_part(model, keypoints: np.ndarray, config: RegistrationConfig, viewpoint: np.ndarray) -> np.ndarray:
    """The hand-crafted columns' source at ``keypoints`` (normals facing ``viewpoint``): the model's
    learned FPFH head on FPFH at its radii when it has one (:mod:`dbenet_core.model.fpfh_head`),
    else the preset's 33-d FPFH."""
    if not model.config.has_fpfh_head:
        return fpfh_at(to_open3d(keypoints), config, viewpoint)
    from dbenet_core.model.fpfh_head import describe_histograms

    histograms = multiscale_fpfh(keypoints, model.config.voxel_size, model.config.fpfh_head_radius_factors,
                                 model.config.fpfh_head_max_nn, viewpoint)
    return describe_histograms(model.fpfh_head, histograms)


def fpfh_part(fpfh: np.ndarray, weight: float) -> np.ndarray:
    """The FPFH columns of a fused descriptor: ``weight * FPFH / |FPFH|`` row by row (an all-zero
    FPFH row, a point without neighbours, stays zero); float32."""
    norms = np.linalg.norm(fpfh, axis=1, keepdims=True)
    return (weight * np.divide(fpfh, norms, out=np.zeros_like(fpfh), where=norms > 0)).astype(np.float32)


def network_scale(weight: float) -> float:
    """Factor of the network's columns in a fused descriptor, so that rows stay unit length."""
    return float(np.sqrt(1.0 - weight**2))


def fuse_descriptors(network: np.ndarray, fpfh: np.ndarray, weight: float) -> np.ndarray:
    """``[w * FPFH / |FPFH|, sqrt(1 - w^2) * network]`` row by row, float32: unit rows when the
    network's are and the FPFH row is not all zero."""
    return np.concatenate([fpfh_part(fpfh, weight), network_scale(weight) * network], axis=1).astype(np.float32)
