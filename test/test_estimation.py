"""dbenet_core.estimation: information and covariance of an estimate, ICP refinement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import ConfigError, GateConfig, RefineConfig, RegistrationConfig
from dbenet_core.estimation import (
    UNKNOWN_VARIANCE,
    covariance_from_information,
    open3d_to_xyzrpy,
    point_to_point_information,
    refine_point_to_plane,
)
from dbenet_core.geometry import make_transform

from terrain import KNOWN_MOTION, fpfh_config, terrain_features, terrain_pair  # noqa: F401 (fixtures)


def test_point_to_point_information_matches_open3d_in_xyz_rpy_order():
    import open3d as o3d

    points = np.random.default_rng(0).random((200, 3)) * [2.0, 1.0, 0.5] + [1.0, -3.0, 0.2]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    open3d_information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(cloud, cloud, 0.01, np.eye(4))
    np.testing.assert_allclose(point_to_point_information(points), open3d_to_xyzrpy(open3d_information), rtol=1e-9, atol=1e-9)
    information = point_to_point_information(points)
    assert np.allclose(information[:3, :3], 200 * np.eye(3))
    covariance = covariance_from_information(information, inlier_rmse=0.01, num_points=200)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    assert covariance[0, 0] == pytest.approx(1e-4 * np.linalg.inv(information)[0, 0], rel=1e-6)


def test_degenerate_covariance_is_capped_and_stays_positive_definite():
    collinear = np.array([[-1.0, 0.5, 0.0], [0.0, 0.5, 0.0], [1.0, 0.5, 0.0]])  # rotation about the line is free
    covariance = covariance_from_information(point_to_point_information(collinear), inlier_rmse=0.5, num_points=3)
    variances = np.linalg.eigvalsh(covariance)
    assert variances.min() > 0 and variances.max() <= UNKNOWN_VARIANCE * (1 + 1e-9)
    np.testing.assert_allclose(covariance, covariance.T)


def test_icp_normals_use_the_configured_neighbour_count(terrain_features):
    """``refine.normal_max_nn`` (was a literal 30 in the ICP) reaches the normal estimation."""
    source, target = (features.keypoints for features in terrain_features)
    default = fpfh_config(refine=RefineConfig(method="point_to_plane"))
    few = fpfh_config(refine=RefineConfig(method="point_to_plane", normal_max_nn=3))
    assert RegistrationConfig.from_dict({"refine": {"method": "point_to_plane", "normal_max_nn": 3}}).refine == few.refine
    runs = [refine_point_to_plane(source, target, [KNOWN_MOTION], config) for config in (default, few)]
    assert not np.allclose(runs[0].information, runs[1].information), "normals from 3 neighbours are other planes"
