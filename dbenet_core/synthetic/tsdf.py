"""3DMatch's fragment recipe: Kinect-like depth frames fused by TSDF integration (Open3D).

3DMatch fuses 50 consecutive depth frames into a TSDF (6 mm voxels, truncation 5 voxels) over a 3 m
cube in the first frame's camera frame (x, y in [-1.5, 1.5] m, z in [0.5, 3.5] m) and keeps the
surface points (../shared/SENSORS_AND_TRAINING.md section 2). Here the frames come from
:func:`kinect.kinect_depth`; Open3D's TSDF integration (``o3d.t.geometry.VoxelBlockGrid``, voxel
3/512 m as in the Open3D re-implementation) fuses them, the surface points (zero crossings of the
TSDF, seen by at least ``min_weight`` frames) are extracted and cropped to that cube. Points are in
the fragment frame (the first frame's OpenCV camera frame). Only depth is fused: a point's colour is
that of the closest scene triangle (what the frames' colours average to on the flat-coloured
materials here), which leaves the points as they were and saves 40 % of the integration time.

The legacy ``o3d.pipelines.integration.ScalableTSDFVolume`` is not used: with the pinned Open3D
(0.20.0) it extracts no point at all, even from a real Kinect frame integrated five times
(docs/SYNTHETIC.md); Open3D's maintainers name the VoxelBlockGrid as its replacement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from dbenet_core.geometry import invert_transform, transform_points
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.kinect import KinectNoise, image_shape, kinect_depth, render_depth
from dbenet_core.synthetic.sensors import DepthCamera, Raycaster

THREEDMATCH_VOLUME = ((-1.5, 1.5), (-1.5, 1.5), (0.5, 3.5))  # metres, in the fragment frame


@dataclass
class TsdfOptions:
    """TSDF fusion: ``voxel_length`` (metres), truncation ``trunc_voxels`` (in voxels), surface
    points seen by at least ``min_weight`` frames; ``crop_to_volume`` keeps only the points inside
    :data:`THREEDMATCH_VOLUME`."""

    voxel_length: float = 3.0 / 512.0
    trunc_voxels: float = 5.0
    min_weight: float = 2.0
    crop_to_volume: bool = True

    def __post_init__(self) -> None:
        if not (self.voxel_length > 0.0 and self.trunc_voxels >= 1.0 and self.min_weight >= 0.0):
            raise SyntheticError(f"need voxel_length > 0, trunc_voxels >= 1, min_weight >= 0; got {self.voxel_length}, "
                                 f"{self.trunc_voxels}, {self.min_weight}")


def intrinsic_of(camera: DepthCamera) -> np.ndarray:
    """3 x 3 intrinsics of ``camera``'s images at its stride (pixel u of the image is column u x stride)."""
    s = camera.stride
    return np.array([[camera.fx / s, 0.0, camera.cx / s], [0.0, camera.fy / s, camera.cy / s], [0.0, 0.0, 1.0]])


def tsdf_fragment(camera: DepthCamera, noise: KinectNoise, raycaster: Raycaster, poses: np.ndarray,
                  options: TsdfOptions, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Fuse Kinect-like frames taken at ``poses`` (T_world_camera [F, 4, 4]) into one fragment:
    surface points [N, 3] float32 in the first frame's camera frame and their colours [N, 3] in [0, 1]."""
    rows, columns = image_shape(camera)
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32, o3d.core.float32),
        attr_channels=(1, 1), voxel_size=options.voxel_length, block_resolution=8, block_count=20000)
    intrinsic = o3d.core.Tensor(intrinsic_of(camera), o3d.core.float64)
    T_fragment_world = invert_transform(poses[0])
    for T_world_camera in poses:
        render = render_depth(camera, raycaster, T_world_camera)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(kinect_depth(render, camera, noise, rng).reshape(rows, columns, 1)))
        extrinsic = o3d.core.Tensor(invert_transform(T_fragment_world @ T_world_camera), o3d.core.float64)
        blocks = grid.compute_unique_block_coordinates(depth, intrinsic, extrinsic, 1.0, camera.max_depth,
                                                       trunc_voxel_multiplier=options.trunc_voxels)
        grid.integrate(blocks, depth, intrinsic, extrinsic, 1.0, camera.max_depth, trunc_voxel_multiplier=options.trunc_voxels)
    try:
        cloud = grid.extract_point_cloud(weight_threshold=options.min_weight)
        points = cloud.point.positions.numpy().astype(np.float32)
    except RuntimeError:  # Open3D raises when no voxel passes the weight threshold
        points = np.zeros((0, 3), np.float32)
    if options.crop_to_volume and len(points):
        low, high = np.array(THREEDMATCH_VOLUME).T
        points = points[np.all((points >= low) & (points <= high), axis=1)]
    if not len(points):
        return points, np.zeros((0, 3), np.float32)
    return points, raycaster.surface_colors(transform_points(points, poses[0]))
