"""dbenet_core.geometry: transforms, pose errors, motion scaling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import (
    invert_transform,
    make_transform,
    rotation_angle_deg,
    scale_motion,
    transform_errors,
    transform_points,
)

from terrain import KNOWN_MOTION


def test_geometry_helpers():
    points = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 50.0]])
    moved = transform_points(points, KNOWN_MOTION)
    np.testing.assert_allclose(transform_points(moved, invert_transform(KNOWN_MOTION)), points, atol=1e-12)
    np.testing.assert_allclose(invert_transform(KNOWN_MOTION) @ KNOWN_MOTION, np.eye(4), atol=1e-12)
    rotation_error, translation_error = transform_errors(KNOWN_MOTION, np.eye(4))
    assert rotation_error == pytest.approx(np.degrees(Rotation.from_matrix(KNOWN_MOTION[:3, :3]).magnitude()))
    assert translation_error == pytest.approx(np.linalg.norm([0.4, -0.2, 0.1]))


def test_scale_motion_extrapolates_a_constant_velocity():
    step = make_transform(Rotation.from_euler("z", 3.0, degrees=True).as_matrix(), [0.15, 0.0, 0.0])
    np.testing.assert_allclose(scale_motion(step, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(scale_motion(step, 1.0), step, atol=1e-12)
    doubled = scale_motion(step, 2.0)
    assert rotation_angle_deg(doubled[:3, :3]) == pytest.approx(6.0)
    np.testing.assert_allclose(doubled[:3, 3], [0.3, 0.0, 0.0])
