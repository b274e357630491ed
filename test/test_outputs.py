"""The odometry messages of :class:`~dbenet_ros.outputs.OutputBuilder` (rosbags flavour, what replay
writes; the node builds the same in rclpy classes): frames, stamps, poses, twist, /tf, markers and
the aligned cloud of each kind of step, against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.geometry import make_transform, transform_points
from dbenet_core.odometry import OdometryStep
from dbenet_core.registration import RegistrationResult
from dbenet_ros.outputs import ALIGNED_POINTS, CORRESPONDENCES, ODOMETRY, POSE, TF, OutputBuilder, OutputOptions
from msg_tools.messages import jazzy_typestore, stamp_ns_of
from msg_tools.pointcloud2 import decode_pointcloud2
from msg_tools.poses import pose_msg_to_matrix, pose_to_matrix

FRAME = "velodyne"
FIRST_NS, SECOND_NS = 10**9, 10**9 + 500_000_000  # 0.5 s apart
MOTION = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 0.0, 0.0])
COVARIANCE = np.diag([1e-4, 4e-4, 9e-4, 1e-6, 2e-6, 3e-6])
POINTS = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])


def registration(T_target_source: np.ndarray) -> RegistrationResult:
    """An accepted registration of POINTS (source) onto their image under ``T_target_source``."""
    return RegistrationResult(
        transformation=T_target_source, accepted=True, reason=None, fitness=1.0, inlier_rmse=0.01, num_inliers=3,
        source_keypoints=POINTS, target_keypoints=transform_points(POINTS, T_target_source),
        correspondences=np.array([[0, 0], [1, 1], [2, 2]]), inlier_mask=np.array([True, True, False]),
        covariance=COVARIANCE, timings={})


def learned_step(pose: np.ndarray, T_target_source: np.ndarray = MOTION) -> OdometryStep:
    """A step whose motion (MOTION from the previous scan) the learned registration estimated,
    against the previous scan (``T_target_source`` = MOTION) or an older keyframe."""
    return OdometryStep(pose, True, False, 0, result=registration(T_target_source), estimator="learned",
                        motion=MOTION, covariance=COVARIANCE)


@pytest.fixture
def builder() -> OutputBuilder:
    """A builder with every output on, after a first scan at the origin stamped FIRST_NS."""
    built = OutputBuilder(OutputOptions(markers=True, aligned=True, tf=True), flavour="rosbags")
    first = built.odometry_step(OdometryStep(np.eye(4), True, False, 0), POINTS, FIRST_NS, FRAME)
    assert set(first) == {ODOMETRY, TF}, "a first scan publishes only its pose"
    return built


def test_a_learned_step_publishes_every_output_with_its_frames_and_stamps(builder):
    pose = MOTION.copy()
    messages = builder.odometry_step(learned_step(pose), POINTS, SECOND_NS, FRAME)
    assert set(messages) == {ODOMETRY, TF, POSE, CORRESPONDENCES, ALIGNED_POINTS}

    relative = messages[POSE]
    assert (relative.header.frame_id, stamp_ns_of(relative.header)) == (FRAME, SECOND_NS)
    np.testing.assert_allclose(pose_msg_to_matrix(relative.pose.pose), MOTION, atol=1e-12)
    np.testing.assert_allclose(np.reshape(relative.pose.covariance, (6, 6)), COVARIANCE)

    (transform,) = messages[TF].transforms
    assert (transform.header.frame_id, transform.child_frame_id, stamp_ns_of(transform.header)) == ("odom", FRAME, SECOND_NS)
    t, q = transform.transform.translation, transform.transform.rotation
    np.testing.assert_allclose(pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w)), pose, atol=1e-12)
    odometry = messages[ODOMETRY]
    assert (odometry.header.frame_id, odometry.child_frame_id, stamp_ns_of(odometry.header)) == ("odom", FRAME, SECOND_NS)
    np.testing.assert_allclose(pose_msg_to_matrix(odometry.pose.pose), pose, atol=1e-12)
    store = jazzy_typestore()
    for message, msgtype in ((relative, "geometry_msgs/msg/PoseWithCovarianceStamped"), (odometry, "nav_msgs/msg/Odometry"),
                             (messages[TF], "tf2_msgs/msg/TFMessage")):
        assert message.__msgtype__ == msgtype and len(store.serialize_cdr(message, msgtype)) > 0, "writable to a bag"
    assert transform.__msgtype__ == "geometry_msgs/msg/TransformStamped"

    # The markers and the aligned cloud lie in the target (previous) scan's frame and carry its stamp.
    markers = messages[CORRESPONDENCES].markers
    assert markers and all((m.header.frame_id, stamp_ns_of(m.header)) == (FRAME, FIRST_NS) for m in markers)
    aligned = messages[ALIGNED_POINTS]
    assert (aligned.header.frame_id, stamp_ns_of(aligned.header)) == (FRAME, FIRST_NS)
    np.testing.assert_allclose(decode_pointcloud2(aligned).xyz, transform_points(POINTS, MOTION), atol=1e-6)


def test_a_registration_against_an_older_keyframe_is_drawn_in_the_previous_scan_frame(builder):
    """The learned estimate came from a keyframe 2 m behind the previous scan (T_keyframe_source);
    the markers and the aligned cloud are moved into the previous scan's frame by T_previous_keyframe."""
    T_previous_keyframe = make_transform(np.eye(3), [-2.0, 0.0, 0.0])
    T_keyframe_source = np.linalg.inv(T_previous_keyframe) @ MOTION
    messages = builder.odometry_step(learned_step(MOTION.copy(), T_keyframe_source), POINTS, SECOND_NS, FRAME)
    np.testing.assert_allclose(decode_pointcloud2(messages[ALIGNED_POINTS]).xyz, transform_points(POINTS, MOTION),
                               atol=1e-6)
    lines = [m for m in messages[CORRESPONDENCES].markers if len(m.points)]
    ends = np.array([[p.x, p.y, p.z] for m in lines for p in m.points])
    np.testing.assert_allclose(np.unique(ends.round(6), axis=0), np.unique(transform_points(POINTS, MOTION).round(6), axis=0),
                               atol=1e-6)


def test_the_twist_is_the_motion_over_the_stamps_in_the_current_frame(builder):
    """1 m along the previous x and a quarter turn left in 0.5 s: 2 m/s along the current -y,
    pi rad/s about z; variances over dt^2, x and y swapped by the turn."""
    odometry = builder.odometry_step(learned_step(MOTION.copy()), POINTS, SECOND_NS, FRAME)[ODOMETRY]
    twist = odometry.twist.twist
    assert (twist.linear.x, twist.linear.y, twist.linear.z) == pytest.approx((0.0, -2.0, 0.0), abs=1e-12)
    assert (twist.angular.x, twist.angular.y, twist.angular.z) == pytest.approx((0.0, 0.0, np.pi), abs=1e-12)
    expected = np.diag([4e-4, 1e-4, 9e-4, 2e-6, 1e-6, 3e-6]) / 0.25
    np.testing.assert_allclose(np.reshape(odometry.twist.covariance, (6, 6)), expected, atol=1e-15)


def test_a_step_at_the_same_stamp_has_no_twist_and_a_rejection_publishes_nothing(builder):
    step = OdometryStep(MOTION.copy(), True, False, 0, result=registration(MOTION), estimator="tracking",
                        motion=MOTION, covariance=COVARIANCE)  # the learned check ran, tracking gave the pose
    messages = builder.odometry_step(step, POINTS, FIRST_NS, FRAME)
    assert CORRESPONDENCES not in messages and ALIGNED_POINTS not in messages, "only a learned estimate has matches"
    twist = messages[ODOMETRY].twist
    assert np.all(np.isfinite(twist.covariance))
    assert (twist.twist.linear.x, twist.twist.linear.y, twist.twist.angular.z) == (0.0, 0.0, 0.0)
    rejected = OdometryStep(MOTION.copy(), False, False, 1)
    assert builder.odometry_step(rejected, POINTS, SECOND_NS, FRAME) == {}
