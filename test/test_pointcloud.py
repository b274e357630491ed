"""dbenet_core.pointcloud: range crop and voxel grid."""

from __future__ import annotations

import numpy as np

from dbenet_core.pointcloud import crop_range, voxel_downsample


def test_crop_range_keeps_the_points_within_range_and_the_voxel_grid_one_point_a_cell():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 50.0]])
    assert crop_range(points, 2.0, 10.0).tolist() == [[0.0, 5.0, 0.0]]
    grid = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.31, 0.0, 0.0]])
    assert len(voxel_downsample(grid, 0.1).points) == 2
