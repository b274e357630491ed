"""Pose covariance propagation and the base / sensor composition, against hand-computed cases.

Covariances are 6x6 over (x, y, z, roll, pitch, yaw) of a small motion applied on the left in the
frame named (ROS pose covariance). A rotation error dtheta about the target frame's origin, seen
from the odom frame, is the same rotation about odom's origin plus a translation t x dtheta of
the target's origin t (the lever arm, the skew(t) R block of the adjoint).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import adjoint, make_transform
from dbenet_core.odometry import OdometryStep
from dbenet_ros.outputs import ODOMETRY, ORIGIN_VARIANCE, OutputBuilder, OutputOptions, compose_pose_covariance, twist_of

X, Y, Z, ROLL, PITCH, YAW = range(6)
YAW_90 = Rotation.from_euler("z", 90, degrees=True).as_matrix()


def test_a_yaw_variance_at_a_lever_arm_becomes_a_lateral_variance():
    """Target 2 m ahead of odom, yaw variance s2 about it: in odom, y = -2 dyaw (y var 4 s2, y-yaw -2 s2)."""
    s2 = 1e-4
    relative = np.zeros((6, 6))
    relative[YAW, YAW] = s2
    got = compose_pose_covariance(np.zeros((6, 6)), make_transform(np.eye(3), [2.0, 0.0, 0.0]), relative)
    expected = np.zeros((6, 6))
    expected[Y, Y], expected[Y, YAW], expected[YAW, Y], expected[YAW, YAW] = 4 * s2, -2 * s2, -2 * s2, s2
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_a_pitch_variance_at_a_height_becomes_a_longitudinal_variance():
    """Target 3 m above odom, pitch (about y) variance s2: t x dtheta = (-3 dpitch, 0, 0)."""
    s2 = 4e-6
    relative = np.zeros((6, 6))
    relative[PITCH, PITCH] = s2
    got = compose_pose_covariance(np.zeros((6, 6)), make_transform(np.eye(3), [0.0, 0.0, 3.0]), relative)
    expected = np.zeros((6, 6))
    expected[X, X], expected[X, PITCH], expected[PITCH, X], expected[PITCH, PITCH] = 9 * s2, -3 * s2, -3 * s2, s2
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_a_pure_translation_variance_is_only_rotated():
    """No rotation variance: the lever arm does not matter, a 90 deg yaw swaps the x and y variances."""
    relative = np.diag([1e-4, 4e-4, 9e-4, 0.0, 0.0, 0.0])
    got = compose_pose_covariance(np.zeros((6, 6)), make_transform(YAW_90, [5.0, -3.0, 1.0]), relative)
    np.testing.assert_allclose(got, np.diag([4e-4, 1e-4, 9e-4, 0.0, 0.0, 0.0]), atol=1e-15)


def test_the_adjoint_moves_a_small_motion_between_frames():
    """T_a_b Exp(d) = Exp(Ad d) T_a_b to first order, for a rotation and a lever arm together."""
    T_a_b = make_transform(Rotation.from_euler("zyx", [30, -10, 5], degrees=True).as_matrix(), [1.0, -2.0, 0.5])
    d = np.array([0.01, -0.02, 0.005, 0.003, -0.001, 0.002]) * 1e-2

    def exp(delta: np.ndarray) -> np.ndarray:
        return make_transform(Rotation.from_rotvec(delta[3:]).as_matrix(), delta[:3])

    np.testing.assert_allclose(T_a_b @ exp(d), exp(adjoint(T_a_b) @ d) @ T_a_b, atol=1e-9)


def test_two_odometry_steps_compose_their_covariances_in_the_odom_frame():
    """Step 1: 1 m ahead with yaw variance a; step 2 (from there) 1 m ahead with yaw variance b.
    In odom: yaw a + b; step 2's yaw error about the first target (1 m ahead) adds y var b, y-yaw -b."""
    a, b = 1e-4, 4e-4
    forward = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    builder = OutputBuilder(OutputOptions(tf=False, markers=False))
    covariances = [np.zeros((6, 6)), np.zeros((6, 6))]
    covariances[0][YAW, YAW], covariances[1][YAW, YAW] = a, b
    builder.odometry_step(OdometryStep(np.eye(4), True, False, 0), np.zeros((0, 3)), 0, "velodyne")
    pose = np.eye(4)
    for index, covariance in enumerate(covariances, start=1):
        pose = pose @ forward
        step = OdometryStep(pose.copy(), True, False, 0, estimator="tracking", motion=forward, covariance=covariance)
        published = builder.odometry_step(step, np.zeros((0, 3)), index * 10**8, "velodyne")[ODOMETRY]
    expected = ORIGIN_VARIANCE * np.eye(6)
    expected[YAW, YAW] += a + b
    expected[Y, Y] += b
    expected[Y, YAW] -= b
    expected[YAW, Y] -= b
    np.testing.assert_allclose(np.reshape(published.pose.covariance, (6, 6)), expected, atol=1e-15)
    position = published.pose.pose.position
    assert (position.x, position.y, position.z) == pytest.approx((2.0, 0.0, 0.0))


def test_the_base_pose_is_the_sensor_motion_through_the_extrinsic():
    """Sensor 1 m left of the base (base +y), looking along base +y (yaw 90 deg): the sensor moving
    1 m along its own x moves the base 1 m along base +y, with no rotation."""
    builder = OutputBuilder(OutputOptions(base_frame="base_link", base_to_sensor=(0.0, 1.0, 0.0, 0.0, 0.0, math.pi / 2),
                                          tf=False, markers=False))
    forward = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    builder.odometry_step(OdometryStep(np.eye(4), True, False, 0), np.zeros((0, 3)), 0, "velodyne")
    step = OdometryStep(forward, True, False, 0, estimator="tracking", motion=forward, covariance=1e-6 * np.eye(6))
    published = builder.odometry_step(step, np.zeros((0, 3)), 10**8, "velodyne")[ODOMETRY]
    pose, twist = published.pose.pose, published.twist.twist
    assert (pose.position.x, pose.position.y, pose.position.z) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w) == pytest.approx((0, 0, 0, 1))
    assert published.child_frame_id == "base_link"
    assert (twist.linear.x, twist.linear.y, twist.linear.z) == pytest.approx((0.0, 10.0, 0.0), abs=1e-9)


def test_the_twist_covariance_of_a_turn_moves_with_the_rotation():
    """A 90 deg yaw in 1 s: the previous frame's x / y variances swap in the current frame, and the
    x-y cross term changes sign (R^T C R with R = yaw 90 deg)."""
    motion = make_transform(YAW_90, [0.0, 0.0, 0.0])
    covariance = np.zeros((6, 6))
    covariance[:2, :2] = [[1.0, 0.3], [0.3, 2.0]]
    twist, got = twist_of(motion, covariance, 1.0)
    np.testing.assert_allclose(twist, [0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(got[:2, :2], [[2.0, -0.3], [-0.3, 1.0]], atol=1e-12)
