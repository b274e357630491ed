"""dbenet_core.estimation: information and covariance of an estimate, acceptance gates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import ConfigError, GateConfig, RefineConfig, RegistrationConfig
from dbenet_core.estimation import (
    UNKNOWN_VARIANCE,
    check_ambiguity,
    check_gates,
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


def test_gates_name_the_failing_gate():
    config = fpfh_config(gates=GateConfig(min_inliers=10, min_fitness=0.2, max_translation=0.5, max_rotation_deg=10.0,
                                          max_ambiguity=0.7))
    step = make_transform(np.eye(3), [0.3, 0.0, 0.0])
    assert check_gates(50, 0.5, 0.01, step, None, config) is None
    assert check_ambiguity(0.7, config) is None
    assert "max_ambiguity" in check_ambiguity(0.75, config)
    assert "min_inliers" in check_gates(5, 0.5, 0.01, step, None, config)
    assert "min_fitness" in check_gates(50, 0.1, 0.01, step, None, config)
    assert "max_inlier_rmse" in check_gates(50, 0.5, 1.0, step, None, config)
    assert "max_translation" in check_gates(50, 0.5, 0.01, step @ step, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, step @ step, step, config) is None
    turn = make_transform(Rotation.from_euler("z", 15, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    assert "max_rotation_deg" in check_gates(50, 0.5, 0.01, turn, np.eye(4), config)
    assert check_gates(50, 0.5, 0.01, turn @ step @ step, None, config) is None, "no prior: no jump gates"
    assert "finite" in check_gates(50, np.nan, 0.01, step, None, config)
    assert "finite" in check_gates(50, 0.5, 0.01, np.full((4, 4), np.nan), None, config)
    with pytest.raises(ConfigError, match="max_ambiguity"):
        GateConfig(max_ambiguity=0.0)


def test_icp_normals_use_the_configured_neighbour_count(terrain_features):
    """``refine.normal_max_nn`` (was a literal 30 in the ICP) reaches the normal estimation."""
    source, target = (features.keypoints for features in terrain_features)
    default = fpfh_config(refine=RefineConfig(method="point_to_plane"))
    few = fpfh_config(refine=RefineConfig(method="point_to_plane", normal_max_nn=3))
    assert RegistrationConfig.from_dict({"refine": {"method": "point_to_plane", "normal_max_nn": 3}}).refine == few.refine
    runs = [refine_point_to_plane(source, target, [KNOWN_MOTION], config) for config in (default, few)]
    assert not np.allclose(runs[0].information, runs[1].information), "normals from 3 neighbours are other planes"
