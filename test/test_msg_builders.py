"""Message builders (poses, odometry, TF, markers, diagnostics) in both flavours, and time pairing."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import serialize_message
from scipy.spatial.transform import Rotation

from msg_tools.diagnostics import diagnostic_array
from msg_tools.markers import correspondence_markers
from msg_tools.messages import MessageError, jazzy_typestore, make_time, stamp_ns_of
from msg_tools.pairing import ApproxTimePairer
from msg_tools.poses import (
    Tf2MsgsUnavailableError,
    matrix_to_pose,
    odometry,
    pose_msg_to_matrix,
    pose_stamped,
    pose_to_matrix,
    pose_with_covariance_stamped,
    tf_message,
    transform_stamped,
)
from msg_tools.quaternions import rotation_to_quaternion

TF2_MSGS_AVAILABLE = importlib.util.find_spec("tf2_msgs") is not None
STAMP_NS = 1_663_929_585_478_487_730


def rigid_transform(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(scale=10.0, size=3)
    return T


def covariance_pattern() -> np.ndarray:
    """cov[i, j] = 10 i + j (+ 100 so nothing is zero): shows the storage order."""
    return 100.0 + 10.0 * np.arange(6)[:, None] + np.arange(6)[None, :]


@settings(max_examples=50, derandomize=True, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_matrix_pose_round_trip_with_normalised_xyzw_quaternion(seed: int) -> None:
    T = rigid_transform(seed)
    position, quaternion = matrix_to_pose(T)
    assert np.isclose(np.linalg.norm(quaternion), 1.0) and quaternion[3] >= 0
    np.testing.assert_allclose(pose_to_matrix(position, quaternion), T, atol=1e-12)
    np.testing.assert_allclose(pose_to_matrix(position, 3.0 * quaternion), T, atol=1e-12)


def test_rotation_to_quaternion_has_non_negative_w_and_round_trips() -> None:
    for rotvec in ([0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.0, 0.0, np.pi - 1e-3], [2.0, 1.0, -1.5]):
        rotation = Rotation.from_rotvec(rotvec).as_matrix()
        quaternion = rotation_to_quaternion(rotation)
        assert quaternion[3] >= 0.0 and np.linalg.norm(quaternion) == pytest.approx(1.0)
        np.testing.assert_allclose(Rotation.from_quat(quaternion).as_matrix(), rotation, atol=1e-12)


def test_quaternion_order_is_x_y_z_w() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    _, quaternion = matrix_to_pose(T)
    np.testing.assert_allclose(quaternion, [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])


@pytest.mark.parametrize(
    ("T", "problem"),
    [
        (np.eye(3), "shape"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not rigid"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "not rigid"),
        (np.full((4, 4), np.nan), "NaN"),
    ],
)
def test_matrix_to_pose_rejects_non_rigid_input(T: np.ndarray, problem: str) -> None:
    with pytest.raises(MessageError, match=problem):
        matrix_to_pose(T)


def test_pose_to_matrix_rejects_zero_quaternion() -> None:
    with pytest.raises(MessageError, match="zero norm"):
        pose_to_matrix([0, 0, 0], [0, 0, 0, 0])


def test_time_conversions_round_trip() -> None:
    for flavour in ("rclpy", "rosbags"):
        time = make_time(STAMP_NS, flavour)
        assert (time.sec, time.nanosec) == (1_663_929_585, 478_487_730)
        assert stamp_ns_of(time) == STAMP_NS
    with pytest.raises(MessageError, match="non-negative"):
        make_time(-1)


def build_all(flavour):
    """Every builder once, with the same inputs, in ``flavour``."""
    T = rigid_transform(3)
    transform = transform_stamped(T, stamp_ns=STAMP_NS, frame_id="odom", child_frame_id="base", flavour=flavour)
    source = np.arange(12, dtype=float).reshape(4, 3)
    messages = {
        "geometry_msgs/msg/PoseStamped": pose_stamped(T, stamp_ns=STAMP_NS, frame_id="map", flavour=flavour),
        "geometry_msgs/msg/PoseWithCovarianceStamped": pose_with_covariance_stamped(
            T, covariance_pattern(), stamp_ns=STAMP_NS, frame_id="map", flavour=flavour
        ),
        "geometry_msgs/msg/TransformStamped": transform,
        "nav_msgs/msg/Odometry": odometry(
            T,
            covariance_pattern(),
            stamp_ns=STAMP_NS,
            frame_id="odom",
            child_frame_id="base",
            twist=[1, 2, 3, 0.1, 0.2, 0.3],
            twist_covariance=np.eye(6),
            flavour=flavour,
        ),
        "visualization_msgs/msg/MarkerArray": correspondence_markers(
            source, source + 1.0, np.array([True, False, True, False]), stamp_ns=STAMP_NS, frame_id="map",
            flavour=flavour,
        ),
        "diagnostic_msgs/msg/DiagnosticArray": diagnostic_array(
            "dbenet: registration", "WARN", "low fitness", {"fitness": 0.25, "inliers": 12}, stamp_ns=STAMP_NS,
            flavour=flavour,
        ),
    }
    return T, messages


def test_rclpy_and_rosbags_builders_give_the_same_messages() -> None:
    """rclpy messages are constructible, serialise, and read back in rosbags equal to the rosbags build."""
    store = jazzy_typestore()
    _, rclpy_messages = build_all("rclpy")
    _, rosbags_messages = build_all(store)
    for msgtype, rclpy_msg in rclpy_messages.items():
        from_rclpy = store.deserialize_cdr(bytes(serialize_message(rclpy_msg)), msgtype)
        expected = store.serialize_cdr(rosbags_messages[msgtype], msgtype)
        assert store.serialize_cdr(from_rclpy, msgtype) == expected, msgtype


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_pose_messages_carry_the_transform_and_row_major_covariance(flavour: str) -> None:
    T, messages = build_all(flavour)
    stamped = messages["geometry_msgs/msg/PoseWithCovarianceStamped"]
    np.testing.assert_allclose(pose_msg_to_matrix(stamped.pose.pose), T, atol=1e-12)
    covariance = np.asarray(stamped.pose.covariance)
    assert covariance[1] == 101.0 and covariance[6] == 110.0 and covariance[35] == 155.0
    odom = messages["nav_msgs/msg/Odometry"]
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base")
    np.testing.assert_array_equal(np.asarray(odom.pose.covariance).reshape(6, 6), covariance_pattern())
    assert (odom.twist.twist.linear.y, odom.twist.twist.angular.z) == (2.0, 0.3)
    transform = messages["geometry_msgs/msg/TransformStamped"].transform
    t, q = transform.translation, transform.rotation
    np.testing.assert_allclose(pose_to_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w)), T, atol=1e-12)
    assert stamp_ns_of(messages["geometry_msgs/msg/PoseStamped"].header) == STAMP_NS


def test_covariance_must_be_6x6() -> None:
    with pytest.raises(MessageError, match="shape"):
        pose_with_covariance_stamped(np.eye(4), np.eye(3), stamp_ns=0, frame_id="map", flavour="rosbags")


def test_tf_message_in_rosbags_flavour() -> None:
    store = jazzy_typestore()
    transform = transform_stamped(np.eye(4), stamp_ns=1, frame_id="odom", child_frame_id="base", flavour=store)
    message = tf_message([transform, transform], flavour=store)
    assert message.__msgtype__ == "tf2_msgs/msg/TFMessage" and len(message.transforms) == 2
    assert store.deserialize_cdr(store.serialize_cdr(message, message.__msgtype__), message.__msgtype__) == message


@pytest.mark.skipif(TF2_MSGS_AVAILABLE, reason="tf2_msgs is installed: the rclpy TFMessage path is tested instead")
def test_rclpy_tf_message_fails_clearly_without_tf2_msgs() -> None:
    transform = transform_stamped(np.eye(4), stamp_ns=1, frame_id="odom", child_frame_id="base", flavour="rclpy")
    with pytest.raises(Tf2MsgsUnavailableError, match="tf2_msgs is not importable"):
        tf_message([transform], flavour="rclpy")
    assert issubclass(Tf2MsgsUnavailableError, ImportError)


@pytest.mark.skipif(not TF2_MSGS_AVAILABLE, reason="tf2_msgs is not installed here (not on the package index)")
def test_rclpy_tf_message_with_tf2_msgs() -> None:
    transform = transform_stamped(np.eye(4), stamp_ns=1, frame_id="odom", child_frame_id="base", flavour="rclpy")
    assert len(tf_message([transform], flavour="rclpy").transforms) == 1


def marker_inputs(num_inliers: int, num_outliers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    count = num_inliers + num_outliers
    source = rng.normal(size=(count, 3))
    mask = np.zeros(count, dtype=bool)
    mask[rng.choice(count, num_inliers, replace=False)] = True
    return source, source + [0.0, 0.0, 1.0], mask


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_markers_are_capped_coloured_and_expire(flavour: str) -> None:
    source, target, mask = marker_inputs(300, 900)
    array = correspondence_markers(
        source, target, mask, stamp_ns=STAMP_NS, frame_id="map", namespace="dbenet", lifetime_s=0.5, max_markers=100,
        flavour=flavour,
    )
    inlier_marker, outlier_marker = array.markers
    assert len(inlier_marker.points) == 2 * 50 and len(outlier_marker.points) == 2 * 50
    assert (inlier_marker.color.g, outlier_marker.color.r) == (pytest.approx(0.9), pytest.approx(0.9))
    assert inlier_marker.color.r < 0.5 and outlier_marker.color.g < 0.5
    for marker in array.markers:
        assert (marker.ns, marker.header.frame_id, marker.type) == ("dbenet", "map", 5)
        assert (marker.lifetime.sec, marker.lifetime.nanosec) == (0, 500_000_000)
    inlier_sources = {tuple(row) for row in source[mask]}
    drawn = [(p.x, p.y, p.z) for p in inlier_marker.points[::2]]
    assert all(point in inlier_sources for point in drawn)
    ends = [(p.x, p.y, p.z) for p in inlier_marker.points[1::2]]
    np.testing.assert_allclose(np.array(ends) - np.array(drawn), np.tile([0.0, 0.0, 1.0], (50, 1)))


def test_markers_draw_every_inlier_when_few_and_delete_empty_groups() -> None:
    source, target, mask = marker_inputs(7, 0)
    inlier_marker, outlier_marker = correspondence_markers(
        source, target, mask, stamp_ns=0, frame_id="map", max_markers=100, flavour="rosbags"
    ).markers
    assert len(inlier_marker.points) == 14 and inlier_marker.action == 0
    assert len(outlier_marker.points) == 0 and outlier_marker.action == 2


def test_markers_sampling_is_reproducible_and_inputs_checked() -> None:
    source, target, mask = marker_inputs(10, 400)
    first, second = (
        correspondence_markers(
            source, target, mask, stamp_ns=0, frame_id="map", max_markers=60, seed=3, flavour="rosbags"
        )
        for _ in range(2)
    )
    assert [p.x for p in first.markers[1].points] == [p.x for p in second.markers[1].points]
    assert len(first.markers[0].points) == 20 and len(first.markers[1].points) == 100
    with pytest.raises(MessageError, match="inlier_mask"):
        correspondence_markers(source, target, mask.astype(int), stamp_ns=0, frame_id="map")


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_diagnostic_array_levels_and_values(flavour: str) -> None:
    array = diagnostic_array(
        "dbenet", "ERROR", "rejected", {"fitness": 0.123456789, "ok": False, "count": 3}, stamp_ns=9, hardware_id="cpu",
        flavour=flavour,
    )
    (status,) = array.status
    level = status.level if flavour == "rosbags" else status.level[0]
    assert level == 2 and (status.name, status.message, status.hardware_id) == ("dbenet", "rejected", "cpu")
    assert [(kv.key, kv.value) for kv in status.values] == [("fitness", "0.123457"), ("ok", "false"), ("count", "3")]
    with pytest.raises(MessageError, match="diagnostic level"):
        diagnostic_array("dbenet", "FATAL", "", {}, stamp_ns=0, flavour=flavour)


def test_pairer_pairs_within_slop_and_counts_drops() -> None:
    pairer = ApproxTimePairer(slop_s=0.02, queue_size=3)
    assert pairer.push_source(1_000_000_000, "s1") is None
    assert pairer.push_target(1_010_000_000, "t1") == ("s1", "t1")
    assert pairer.push_target(1_100_000_000, "t2") is None
    assert pairer.push_source(1_150_000_000, "s2") is None  # 50 ms from t2: no pair, t2 can no longer match
    assert pairer.dropped == 1
    assert pairer.push_target(1_160_000_000, "t3") == ("s2", "t3")


def test_pairer_picks_the_closest_and_bounds_its_queues() -> None:
    pairer = ApproxTimePairer(slop_s=0.05, queue_size=2)
    for k, stamp in enumerate((100, 110, 120)):
        assert pairer.push_target(stamp * 1_000_000, f"t{k}") is None
    assert pairer.dropped == 1  # t0 pushed out of the full queue
    assert pairer.push_source(118_000_000, "s") == ("s", "t2")
    assert pairer.dropped == 2  # t1 is older than the match


def test_pairer_resets_when_time_goes_back() -> None:
    pairer = ApproxTimePairer(slop_s=0.01)
    pairer.push_source(5_000_000_000, "late")
    assert pairer.push_source(1_000_000_000, "restart") is None
    assert pairer.push_target(5_000_000_000, "t") is None
    with pytest.raises(MessageError, match="slop_s"):
        ApproxTimePairer(slop_s=-1.0)


def test_tf2_msgs_unavailable_is_in_the_error_family() -> None:
    """A missing optional dependency, not bad input: a DbenetError (and still an ImportError, which
    the ROS node catches), but no InputError."""
    from dbenet_core.errors import DbenetError, InputError

    assert issubclass(Tf2MsgsUnavailableError, DbenetError) and issubclass(Tf2MsgsUnavailableError, ImportError)
    assert not issubclass(Tf2MsgsUnavailableError, InputError)


def test_msg_tools_imports_nothing_from_dbenet_core_or_dbenet_ros() -> None:
    """msg_tools is the layer below the pipeline: importing every one of its modules loads neither."""
    script = (
        "import pkgutil, sys, importlib, msg_tools\n"
        "for module in pkgutil.walk_packages(msg_tools.__path__, 'msg_tools.'):\n"
        "    importlib.import_module(module.name)\n"
        "print(sorted(name for name in sys.modules if name.split('.')[0] in ('dbenet_core', 'dbenet_ros')))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == "[]"
