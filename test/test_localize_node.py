"""dbenet_register's ``mode: localize`` over real rclpy and DDS (issue 30, items 3 and 4): a
synthetic street mapped from its true poses (test/street_map.py, FPFH), a second pass through it
localised by the node from an unknown pose; a scan of another street; /initialpose; map -> odom;
the latched map for a late subscriber; a missing or damaged map. The message builder that the
node and replay share is checked without DDS too (map -> odom, the covariance)."""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import math  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import rclpy  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from dbenet_core.geometry import invert_transform, make_transform, transform_errors, transform_from_xyz_rpy  # noqa: E402
from dbenet_core.localization import LocalizeStep  # noqa: E402
from dbenet_ros.localize_node import OdomBuffer  # noqa: E402
from dbenet_ros.localize_outputs import LocalizeOutputs, OdomPose  # noqa: E402
from dbenet_ros.outputs import POSE, TF, OutputOptions  # noqa: E402
from dbenet_ros.recorder import BackgroundSpinner, TopicRecorder, wait_until  # noqa: E402
from dbenet_ros.register_node import RegisterNode  # noqa: E402
from msg_tools.messages import rclpy_message_class, stamp_ns_of  # noqa: E402
from msg_tools.pointcloud2 import encode_pointcloud2  # noqa: E402
from msg_tools.poses import odometry, pose_msg_to_matrix, pose_with_covariance_stamped, transform_msg_to_matrix  # noqa: E402
from bag_helpers import write_clouds_bag  # noqa: E402
from dbenet_ros.localize_replay import replay_localize  # noqa: E402
from msg_tools.bags import iter_messages  # noqa: E402
from street_map import build_street, fpfh_outdoor, other_street, second_pass  # noqa: E402
from test_node import DOMAIN_ID, context  # noqa: E402, F401 - the rclpy context fixture

REPO = Path(__file__).resolve().parents[1]
SCANS = 10  # the first pass: about 45 m of street, 4 submaps
FRAME = "velo_link"
START_NS = 1_800_000_000 * 10**9
PERIOD_NS = 500_000_000
WAIT_S = 90.0
FIX_LIMITS = (0.3, 2.0)  # m, deg: the target for a first fix
try:
    rclpy_message_class("tf2_msgs/msg/TFMessage")
    TF_TYPE = "tf2_msgs/msg/TFMessage"
except ImportError:  # the PyPI ROS wheels have no tf2_msgs: /tf is checked through the builder below
    TF_TYPE = None
OUTPUTS = {"pose": "geometry_msgs/msg/PoseWithCovarianceStamped", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
           **({"/tf": TF_TYPE} if TF_TYPE else {})}
BASE_TO_SENSOR = [0.4, 0.0, 1.7, 0.0, 0.02, math.pi / 2]  # the sensor on a mast, looking along the base's +y


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """(drive, prior map, described map): the first pass mapped at 0.1 m, its submaps cached beside it."""
    return build_street(tmp_path_factory.mktemp("street"), SCANS)


class Probe:
    """The test's side: publishers of points, /initialpose and an odometry; a recorder of the outputs."""

    def __init__(self, context: rclpy.Context) -> None:
        self.node = rclpy.create_node("dbenet_localize_probe", context=context)
        self.recorder = TopicRecorder(self.node, OUTPUTS)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.points = self.node.create_publisher(PointCloud2, "points", qos)
        self.initial_pose = self.node.create_publisher(PoseWithCovarianceStamped, "/initialpose", qos)
        self.odometry = self.node.create_publisher(Odometry, "odom_in", qos)

    def publish(self, points: np.ndarray, stamp_ns: int) -> None:
        self.points.publish(encode_pointcloud2(points, stamp_ns=stamp_ns, frame_id=FRAME))

    def status(self, stamp_ns: int):
        """The node's diagnostic status for the scan stamped ``stamp_ns`` (waiting for it)."""
        def found():
            return next((msg.status[0] for msg in self.recorder.messages("/diagnostics")
                         if stamp_ns_of(msg.header) == stamp_ns), None)
        assert wait_until(lambda: found() is not None, WAIT_S), f"no diagnostics for {stamp_ns}"
        return found()

    def messages(self, topic: str) -> list:
        return self.recorder.messages(topic)


def values_of(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


@contextmanager
def running(context, street, **parameters) -> Iterator[tuple[RegisterNode, Probe]]:
    """A localize-mode node on the street's map with ``parameters`` (FPFH, one thread) and a probe."""
    defaults = {"mode": "localize", "map_path": str(street[1].path.parent), "descriptor": "fpfh", "threads": 1}
    node = RegisterNode(context=context, parameter_overrides=[
        Parameter(name, value=value) for name, value in {**defaults, **parameters}.items()])
    probe = Probe(context)
    try:
        with BackgroundSpinner([node, probe.node], context=context):
            assert wait_until(lambda: probe.points.get_subscription_count() > 0, 10.0)
            assert wait_until(lambda: all(s.get_publisher_count() > 0 for s in probe.recorder.subscriptions), 10.0)
            yield node, probe
    finally:
        probe.node.destroy_node()
        node.destroy_node()


@pytest.mark.ros  # rclpy over DDS
def test_the_first_fix_from_an_unknown_pose_is_published_and_right_and_another_street_gets_none(context, street) -> None:
    """A scan of another street first: searching, no pose. Then the second pass: the first fix
    from no prior, right to the issue's 0.3 m / 2 deg, then tracked; a pose only with a fix. The
    map, latched, reaches a subscriber that joins after it was published."""
    drive, prior_map, _ = street
    scans = second_pass(drive, [2, 3, 4])
    stamps = [START_NS + k * PERIOD_NS for k in range(len(scans) + 1)]
    with running(context, street) as (node, probe):
        probe.publish(other_street(1).scans[0][:, :3], stamps[0])
        elsewhere = probe.status(stamps[0])
        started = time.perf_counter()
        statuses = []
        for (scan, _), stamp in zip(scans, stamps[1:]):
            probe.publish(scan, stamp)
            statuses.append(probe.status(stamp))
            if len(statuses) == 1:
                print(f"node: first fix {time.perf_counter() - started:.1f} s wall after the scan was published")
        assert wait_until(lambda: len(probe.messages("pose")) == len(scans), 5.0)
        late = node_with_latched_map(context)
        assert wait_until(lambda: late[1], 10.0), "the latched map reaches a late subscriber"
        late[0].destroy_node()
        poses = probe.messages("pose")

    assert values_of(elsewhere)["state"] == "searching" and elsewhere.message.startswith("searching")
    assert [values_of(status)["state"] for status in statuses] == ["localised"] * 3
    assert [values_of(status)["estimator"] for status in statuses] == ["global", "tracking", "tracking"]
    assert [stamp_ns_of(pose.header) for pose in poses] == stamps[1:], "a pose for each localised scan only"
    for pose, (_, truth) in zip(poses, scans):
        assert pose.header.frame_id == "map"
        rotation, translation = transform_errors(pose_msg_to_matrix(pose.pose.pose), truth)
        assert translation <= FIX_LIMITS[0] and rotation <= FIX_LIMITS[1]
    covariance = np.reshape(poses[0].pose.covariance, (6, 6))
    assert np.linalg.eigvalsh(covariance).min() > 0 and np.diag(covariance)[:3].min() >= 0.3**2 - 1e-12
    cloud = late[1][0]
    assert cloud.header.frame_id == "map" and cloud.width == len(prior_map.points)
    if TF_TYPE:
        assert all(msg.transforms[0].child_frame_id == "odom" for msg in probe.messages("/tf"))


def node_with_latched_map(context) -> tuple[rclpy.node.Node, list]:
    """A node created now, subscribing map_points with transient local durability and spun here
    until it gets a message (10 s at most); returns it and the messages it got."""
    node = rclpy.create_node("dbenet_late_map_subscriber", context=context)
    received: list = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(PointCloud2, "map_points", received.append, qos)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    deadline = time.monotonic() + 10.0
    while not received and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    executor.remove_node(node)
    return node, received


@pytest.mark.ros  # rclpy over DDS
def test_initialpose_is_the_prior_and_map_to_odom_follows_the_odometry(context, street) -> None:
    """With a base frame and an extrinsic: an /initialpose in another frame, or with a zero
    quaternion, is refused; one in the map (the base's pose, 0.5 m off) is tracked from, the pose published is the base's. With an
    odometry beside the node: map -> odom from the message at the scan's stamp; a scan with no
    odometry message within odom_tolerance keeps its pose but gets no map -> odom, and a WARN."""
    drive = street[0]
    (scan, truth), (later, later_truth) = second_pass(drive, [5, 6])
    E = transform_from_xyz_rpy(BASE_TO_SENSOR)
    base_truth = truth @ invert_transform(E)
    guess = base_truth @ make_transform(np.eye(3), [0.5, -0.3, 0.0])
    T_odom_base = make_transform(np.eye(3), [3.0, -1.0, 0.0])
    stamps = [START_NS, START_NS + PERIOD_NS]
    with running(context, street, base_frame="base_link", base_to_sensor=BASE_TO_SENSOR, odom_topic="odom_in",
                 odom_tolerance=0.05) as (node, probe):
        assert wait_until(lambda: probe.initial_pose.get_subscription_count() > 0, 10.0)
        probe.initial_pose.publish(pose_with_covariance_stamped(guess, np.eye(6), stamp_ns=stamps[0], frame_id="odom"))
        zero_rotation = PoseWithCovarianceStamped()
        zero_rotation.header.frame_id, zero_rotation.pose.pose.orientation.w = "map", 0.0
        probe.initial_pose.publish(zero_rotation)
        time.sleep(1.0)
        assert node._localize._initial_pose is None, "an /initialpose in another frame, or not a pose, is refused"
        probe.initial_pose.publish(pose_with_covariance_stamped(guess, np.eye(6), stamp_ns=stamps[0], frame_id="map"))
        assert wait_until(lambda: node._localize._initial_pose is not None, 10.0)
        probe.odometry.publish(odometry(T_odom_base, np.eye(6) * 1e-4, stamp_ns=stamps[0], frame_id="odom",
                                        child_frame_id="base_link"))
        time.sleep(0.5)
        probe.publish(scan, stamps[0])
        first = probe.status(stamps[0])
        probe.publish(later, stamps[1])  # the odometry's last message is 0.5 s older: beyond odom_tolerance
        second = probe.status(stamps[1])
        assert wait_until(lambda: len(probe.messages("pose")) == 2, 5.0)
        poses = probe.messages("pose")
        transforms = probe.messages("/tf") if TF_TYPE else []

    assert values_of(first)["initial_pose"] == "used" and values_of(first)["estimator"] == "tracking", first.message
    assert "tracked from the initial pose" in values_of(first)["note"]
    assert values_of(first)["map_to_odom"] == ("published" if TF_TYPE else "off (publish_tf false, or tf2_msgs not "
                                               "importable)") and first.message == "localised (tracking)"
    assert second.message.startswith("localised (") and "; map -> odom not published" in second.message
    assert "0.500 s" in values_of(second)["map_to_odom"]
    for pose, true_sensor in zip(poses, [truth, later_truth]):
        rotation, translation = transform_errors(pose_msg_to_matrix(pose.pose.pose), true_sensor @ invert_transform(E))
        assert translation <= 0.2 and rotation <= 1.0, "the pose published is the base's, through the extrinsic"
    if TF_TYPE:
        assert len(transforms) == 1 and stamp_ns_of(transforms[0].transforms[0].header) == stamps[0]
        T_map_odom = transform_msg_to_matrix(transforms[0].transforms[0].transform)
        assert np.allclose(T_map_odom @ T_odom_base, pose_msg_to_matrix(poses[0].pose.pose), atol=1e-6)


def test_the_builder_publishes_map_to_odom_consistent_with_the_pose_and_the_localizers_covariance() -> None:
    """What the node and replay publish for an accepted pose (rosbags flavour, no DDS): the base's
    pose with the Localizer's covariance unchanged (a fixed extrinsic on the right does not move a
    left perturbation), map -> odom = T_map_base inv(T_odom_base); identity odom when none runs."""
    store = get_typestore(Stores.ROS2_JAZZY)
    options = OutputOptions(base_frame="base_link", base_to_sensor=tuple(BASE_TO_SENSOR))
    builder = LocalizeOutputs(options, store)
    T_map_sensor = make_transform(transform_from_xyz_rpy([0, 0, 0, 0.1, -0.05, 1.2])[:3, :3], [40.0, -7.0, 1.5])
    covariance = np.diag([0.09, 0.1, 0.2, 1e-3, 2e-3, 3e-3])
    step = LocalizeStep(T_map_sensor, covariance, "localised", None, "tracking", {"total": 0.05})
    T_odom_base = make_transform(transform_from_xyz_rpy([0, 0, 0, 0, 0, 0.3])[:3, :3], [1.0, 2.0, 0.0])
    report = builder.step(step, START_NS, FRAME, OdomPose(T_odom_base, "odom"))
    T_map_base = T_map_sensor @ invert_transform(transform_from_xyz_rpy(BASE_TO_SENSOR))
    pose = report.messages[POSE]
    assert np.allclose(pose_msg_to_matrix(pose.pose.pose), T_map_base, atol=1e-9)
    assert np.allclose(np.reshape(pose.pose.covariance, (6, 6)), covariance)
    transform = report.messages[TF].transforms[0]
    assert (transform.header.frame_id, transform.child_frame_id) == ("map", "odom")
    assert np.allclose(transform_msg_to_matrix(transform.transform) @ T_odom_base, T_map_base, atol=1e-9)
    identity = builder.step(step, START_NS, FRAME).messages[TF].transforms[0]
    assert np.allclose(transform_msg_to_matrix(identity.transform), T_map_base, atol=1e-9), "no odometry: odom is the base"
    refused = LocalizeStep(None, None, "lost", "tracking failed", None)
    report = builder.step(refused, START_NS, FRAME)
    assert report.messages == {} and report.level == "ERROR" and report.text == "lost: tracking failed"


@pytest.mark.ros  # rclpy over DDS
@pytest.mark.ros  # rclpy over DDS
def test_until_the_submaps_are_described_the_diagnostics_say_loading_map(context, street, tmp_path) -> None:
    """A map without its submap cache: the node describes it on the worker thread, the executor
    spins meanwhile and /diagnostics says "loading map"; then it localises."""
    folder = tmp_path / "map"
    shutil.copytree(street[1].path.parent, folder, ignore=shutil.ignore_patterns("submaps.*"))
    with running(context, street, map_path=str(folder)) as (node, probe):
        assert wait_until(lambda: node._localize.localizer is not None, WAIT_S), "the submaps are described"
        loading = [msg.status[0] for msg in probe.messages("/diagnostics")]
    assert loading and all(values_of(status)["state"] == "loading map" for status in loading)
    assert loading[0].message.startswith("loading map: describing the submaps of") and (folder / "submaps.npz").is_file()


def test_the_odometry_buffer_keeps_the_newest_in_stamp_order_and_looks_up_within_the_tolerance() -> None:
    buffer = OdomBuffer(tolerance_s=0.05, size=3)
    for stamp_s in (1.0, 2.0, 1.5, 3.0, 4.0):  # one out of order; the two oldest forgotten
        buffer.add(round(stamp_s * 1e9), make_transform(np.eye(3), [stamp_s, 0.0, 0.0]), "odom")
    assert [entry[0] for entry in buffer._entries] == [2 * 10**9, 3 * 10**9, 4 * 10**9]
    assert buffer.at(round(3.04e9), "odom").pose[0, 3] == 3.0
    far = buffer.at(round(3.5e9), "odom")
    assert far.pose is None and far.frame == "odom" and "0.500 s" in far.note
    assert OdomBuffer(0.05).at(0, "odom").note == "no odometry message received yet"


@pytest.mark.parametrize("damage", ["missing", "truncated", "no map_path", "no submap near the trajectory"])
def test_a_missing_or_damaged_map_stops_the_node_with_one_clear_line(tmp_path, street, damage) -> None:
    """Refused at start-up (the map is read in the constructor), or once the worker finds that no
    submap can be described (a trajectory 10 km from the map's points): exit status 2, one line."""
    folder = tmp_path / "map"
    shutil.copytree(street[1].path.parent, folder, ignore=shutil.ignore_patterns("submaps.*"))
    if damage == "missing":
        (folder / "map.pcd").unlink()
    elif damage == "truncated":
        (folder / "map.pcd").write_bytes((folder / "map.pcd").read_bytes()[:300])
    elif damage == "no submap near the trajectory":
        lines = [line.split() for line in (folder / "trajectory_tum.txt").read_text().splitlines()]
        (folder / "trajectory_tum.txt").write_text("".join(
            " ".join([stamp, str(float(x) + 1e4), *rest]) + "\n" for stamp, x, *rest in lines))
    map_path = [] if damage == "no map_path" else ["-p", f"map_path:={folder}"]
    completed = subprocess.run(
        [sys.executable, "-m", "dbenet_ros.register_node", "--ros-args", "-p", "mode:=localize", *map_path,
         "-p", "descriptor:=fpfh"],
        capture_output=True, text=True, timeout=120, cwd=REPO, env={**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID + 2)})
    output = completed.stdout + completed.stderr
    assert completed.returncode == 2, output
    assert "Traceback" not in output and "cannot start" in output, output
    assert ("map_path" in output) if damage == "no map_path" else (str(folder) in output), output
    if damage == "no submap near the trajectory":
        assert "none of the" in output and "submaps could be described" in output, output


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_replay_localize_writes_the_nodes_messages_to_its_output_bag(tmp_path, street) -> None:
    """replay --mode localize's bag/: the latched map once, a diagnostic per cloud (a malformed one
    an ERROR), /pose and /tf only for the accepted poses, map -> odom the base's pose (no odometry
    beside a replay), built by the node's builder."""
    drive, prior_map, _ = street
    scans = second_pass(drive, [2, 3, 4])
    stamps = [START_NS + k * PERIOD_NS for k in range(len(scans) + 1)]
    write_clouds_bag(tmp_path / "bag", [scans[0][0], *[scan for scan, _ in scans]], stamps, malformed={0})
    options = OutputOptions(base_frame="base_link", base_to_sensor=tuple(BASE_TO_SENSOR))
    metrics = replay_localize(tmp_path / "bag", tmp_path / "out", fpfh_outdoor(), prior_map.path.parent,
                              output_options=options)
    assert metrics["counts"]["refused"] == 1 and metrics["counts"]["fixes"] + metrics["counts"]["tracked"] == 3
    messages = {}
    for topic, _, _, msg in iter_messages(tmp_path / "out" / "bag"):
        messages.setdefault(topic, []).append(msg)
    assert len(messages["/map_points"]) == 1 and messages["/map_points"][0].header.frame_id == "map"
    statuses = [msg.status[0] for msg in messages["/diagnostics"]]
    assert [status.level for status in statuses] == [2, 0, 0, 0] and statuses[0].message.startswith("input refused")
    assert [stamp_ns_of(msg.header) for msg in messages["/pose"]] == stamps[1:]
    E = transform_from_xyz_rpy(BASE_TO_SENSOR)
    for pose, transform, (_, truth) in zip(messages["/pose"], messages["/tf"], scans):
        T_map_base = pose_msg_to_matrix(pose.pose.pose)
        rotation, translation = transform_errors(T_map_base, truth @ invert_transform(E))
        assert translation <= FIX_LIMITS[0] and rotation <= FIX_LIMITS[1]
        assert transform.transforms[0].child_frame_id == "odom"
        assert np.allclose(transform_msg_to_matrix(transform.transforms[0].transform), T_map_base, atol=1e-6)
