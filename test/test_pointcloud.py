"""dbenet_core.pointcloud: range crop and voxel grid."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dbenet_core.pointcloud import crop_range, overlap_fraction, voxel_downsample


def test_crop_range_keeps_the_points_within_range_and_the_voxel_grid_one_point_a_cell():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 50.0]])
    assert crop_range(points, 2.0, 10.0).tolist() == [[0.0, 5.0, 0.0]]
    grid = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.31, 0.0, 0.0]])
    assert len(voxel_downsample(grid, 0.1).points) == 2


def test_overlap_fraction_counts_the_points_within_the_distance_of_the_other_cloud():
    tree = cKDTree(np.zeros((1, 3)))
    points = np.array([[0.05, 0.0, 0.0], [0.0, 0.09, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert overlap_fraction(tree, points, 0.1) == 0.5
    assert overlap_fraction(tree, np.empty((0, 3)), 0.1) == 0.0
