"""dbenet_register with real rclpy and DDS: an in-process node, driven and watched by a probe node."""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import math  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from xml.etree import ElementTree  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402
import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from dbenet_core import presets  # noqa: E402
from dbenet_core.checkpoints import CheckpointError  # noqa: E402
from dbenet_core.config import OdometryConfig  # noqa: E402
from dbenet_core.evaluation.metrics import absolute_trajectory_error  # noqa: E402
from dbenet_core.geometry import invert_transform, make_transform, transform_errors, transform_from_xyz_rpy, transform_points  # noqa: E402
from dbenet_core.synthetic import generate_drive  # noqa: E402
from dbenet_core.odometry import OdometryStep  # noqa: E402
from dbenet_ros.outputs import ODOMETRY, OutputBuilder, OutputOptions, twist_of  # noqa: E402
from dbenet_ros.params import PARAMETERS, ParameterError, node_parameters, parameter_defaults, parameter_values  # noqa: E402
from dbenet_ros.recorder import BackgroundSpinner, TopicRecorder, wait_until  # noqa: E402
from dbenet_ros.qos import PROFILE_VARIABLES, use_large_data_profile  # noqa: E402
from dbenet_ros.register_node import RegisterNode, main  # noqa: E402
from msg_tools.messages import stamp_ns_of  # noqa: E402
from msg_tools.pointcloud2 import encode_pointcloud2  # noqa: E402
from msg_tools.poses import pose_msg_to_matrix  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 63
FRAME = "velo_link"
START_NS = 1_700_000_000 * 10**9
NUM_SCANS = 15
WAIT_S = 60.0
FAST = {"descriptor": "fpfh", "voxel_size": 0.5, "max_range": 50.0}
REFINED = {**FAST, "refine": "point_to_plane"}
OUTPUTS = {
    "odometry": "nav_msgs/msg/Odometry",
    "pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "correspondences": "visualization_msgs/msg/MarkerArray",
    "aligned_points": "sensor_msgs/msg/PointCloud2",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
INPUTS = ("points", "source_points", "target_points")


@pytest.fixture(scope="module")
def context() -> Iterator[rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def drive():
    """A short synthetic drive, each scan thinned to a third of its points to keep DDS traffic small."""
    synthetic = generate_drive(num_scans=NUM_SCANS, seed=3)
    synthetic.scans = [scan[::3, :3] for scan in synthetic.scans]
    return synthetic


def stamp_of(drive, index: int) -> int:
    return START_NS + round(float(drive.times[index]) * 1e9)


class Probe:
    """The test's side of the graph: publishers of the node's inputs, a recorder of its outputs."""

    def __init__(self, context: rclpy.Context, input_reliability: ReliabilityPolicy) -> None:
        self.node = rclpy.create_node("dbenet_test_probe", context=context)
        self.recorder = TopicRecorder(self.node, OUTPUTS)
        qos = QoSProfile(depth=10, reliability=input_reliability)
        self.publishers = {topic: self.node.create_publisher(PointCloud2, topic, qos) for topic in INPUTS}

    def publish(self, topic: str, points: np.ndarray, stamp_ns: int, frame_id: str = FRAME) -> None:
        self.publishers[topic].publish(encode_pointcloud2(points, stamp_ns=stamp_ns, frame_id=frame_id))

    def outputs(self, topic: str) -> list:
        return self.recorder.messages(topic)

    def stamps(self, topic: str) -> list[int]:
        return [stamp_ns_of(msg.header) for msg in self.outputs(topic)]

    def status_for(self, stamp_ns: int):
        """The node's diagnostic status for the input stamped ``stamp_ns``, or None (yet)."""
        for msg in self.outputs("/diagnostics"):
            if stamp_ns_of(msg.header) == stamp_ns:
                return msg.status[0]
        return None

    def wait_status(self, stamp_ns: int):
        assert wait_until(lambda: self.status_for(stamp_ns) is not None, WAIT_S), f"no diagnostics for {stamp_ns}"
        return self.status_for(stamp_ns)


def level_of(status) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


def values_of(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


@contextmanager
def running(context: rclpy.Context, *, input_reliability=ReliabilityPolicy.RELIABLE, **parameters) -> Iterator[tuple[RegisterNode, Probe]]:
    """A RegisterNode with ``parameters`` and a probe, both spinning, connected both ways."""
    node = RegisterNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()])
    probe = Probe(context, input_reliability)
    try:
        with BackgroundSpinner([node, probe.node], context=context):
            topics = ("points",) if node.settings.mode == "sequential" else ("source_points", "target_points")
            inputs = [probe.publishers[t] for t in topics]
            outputs = [probe.recorder.subscriptions[list(OUTPUTS).index(t)] for t in ("pose", "/diagnostics")]
            if input_reliability == ReliabilityPolicy.RELIABLE:
                assert wait_until(lambda: all(p.get_subscription_count() > 0 for p in inputs), 10.0)
            assert wait_until(lambda: all(s.get_publisher_count() > 0 for s in outputs), 10.0)
            yield node, probe
    finally:
        probe.node.destroy_node()
        node.destroy_node()


def test_sequential_mode_follows_a_synthetic_drive_with_sim_time(context, drive) -> None:
    stamps = [stamp_of(drive, i) for i in range(NUM_SCANS)]
    with running(context, use_sim_time=True, **REFINED) as (node, probe):
        for index, stamp in enumerate(stamps):
            probe.publish("points", drive.scans[index], stamp)
            assert level_of(probe.wait_status(stamp)) == 0, values_of(probe.status_for(stamp))
        assert wait_until(lambda: len(probe.outputs("odometry")) == NUM_SCANS, 5.0)
        odometry = probe.outputs("odometry")

    assert probe.stamps("odometry") == stamps
    assert probe.stamps("pose") == stamps[1:]
    assert all(msg.header.frame_id == "odom" and msg.child_frame_id == FRAME for msg in odometry)
    estimate = np.array([pose_msg_to_matrix(msg.pose.pose) for msg in odometry])
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses
    ate = absolute_trajectory_error(estimate, truth)
    assert ate.rmse < 0.025, f"ATE RMSE {ate.rmse:.3f} m over {np.linalg.norm(truth[-1][:3, 3]):.1f} m"
    variances = np.array([np.diag(np.reshape(msg.pose.covariance, (6, 6))) for msg in odometry])
    assert (variances > 0).all()
    assert (np.diff(variances[:, 0]) >= 0).all(), "the position variance accumulates along the drive"
    assert all(msg.twist.twist.linear.x > 1.0 for msg in odometry[1:]), "the car drives forward at several m/s"
    markers = probe.outputs("correspondences")
    assert markers and all(m.header.frame_id == FRAME for array in markers for m in array.markers)
    assert set(stamp_ns_of(array.markers[0].header) for array in markers) <= set(stamps[:-1]), \
        "markers (of the learned registrations) lie in the reference (previous) scan's frame and carry its stamp"
    assert any(len(m.points) > 0 for array in markers for m in array.markers)
    ends = np.array([[point.x, point.y, point.z] for array in markers for point in array.markers[0].points])
    lengths = np.linalg.norm(ends[0::2] - ends[1::2], axis=1)
    assert len(lengths) and lengths.max() <= FAST["voxel_size"] * 1.01, "inlier lines join matched points in one frame"


def test_pair_mode_returns_the_known_transform_in_the_target_frame(context, drive) -> None:
    source_index = 4
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses[source_index]
    target_stamp = START_NS
    with running(context, mode="pair", publish_aligned=True, pair_slop=0.05, **REFINED) as (
        node, probe,
    ):
        probe.publish("target_points", drive.scans[0], target_stamp, "target_frame")
        probe.publish("source_points", drive.scans[source_index], target_stamp + 20_000_000, "source_frame")
        probe.publish("source_points", drive.scans[source_index], target_stamp + 5 * 10**9, "lonely")
        assert wait_until(lambda: len(probe.outputs("pose")) == 1, WAIT_S)
        assert wait_until(lambda: len(probe.outputs("aligned_points")) == 1, 5.0)
        time.sleep(1.0)
        status = probe.status_for(target_stamp + 20_000_000)
        poses = probe.outputs("pose")
        received = node.frames_received

    assert len(poses) == 1, "the source without a target within pair_slop is not registered"
    pose = poses[0]
    assert pose.header.frame_id == "target_frame"
    assert stamp_ns_of(pose.header) == target_stamp + 20_000_000
    rotation_error, translation_error = transform_errors(pose_msg_to_matrix(pose.pose.pose), truth)
    assert translation_error < 0.018 and rotation_error < 0.05, (translation_error, rotation_error)  # 5.9 mm, 0.018 deg
    assert np.linalg.eigvalsh(np.reshape(pose.pose.covariance, (6, 6))).min() > 0
    assert level_of(status) == 0 and int(values_of(status)["inliers"]) > 0
    assert received == 3, "frames_received counts messages (like frames_dropped), not pairs"
    assert int(values_of(status)["frames_received"]) >= 2, "target and source were received before the report"
    aligned = probe.outputs("aligned_points")[0]
    assert aligned.header.frame_id == "target_frame" and aligned.width == len(drive.scans[source_index])
    assert probe.outputs("correspondences")[0].markers[0].header.frame_id == "target_frame"
    assert stamp_ns_of(aligned.header) == target_stamp, "points in the target frame carry the target stamp"


def _cloud_without_z(num_points: int, stamp_ns: int) -> PointCloud2:
    msg = encode_pointcloud2(np.zeros((num_points, 3), np.float32), stamp_ns=stamp_ns, frame_id=FRAME)
    msg.fields = [PointField(name=name, offset=4 * k, datatype=PointField.FLOAT32, count=1) for k, name in enumerate("xy")]
    msg.point_step, msg.row_step = 8, 8 * num_points
    msg.data = msg.data[: 8 * num_points]
    return msg


def test_bad_messages_give_diagnostics_and_no_pose_and_the_node_goes_on(context, drive) -> None:
    rng = np.random.default_rng(0)
    bad = {
        "empty": np.zeros((0, 3), np.float32),
        "all NaN": np.full((5000, 3), np.nan, np.float32),
        "one point": np.ones((1, 3), np.float32),
        "two million points": rng.uniform(-50, 50, (2_000_000, 3)).astype(np.float32),
    }
    first, last = START_NS, START_NS + 200_000_000  # two scans: no period yet, so no gap warning
    with running(context, **FAST) as (node, probe):
        probe.publish("points", drive.scans[0], first)
        probe.wait_status(first)
        levels = {}
        for k, (name, points) in enumerate(bad.items(), start=1):
            stamp = first + k * 10_000_000
            probe.publish("points", points, stamp)
            levels[name] = probe.wait_status(stamp)
        missing_stamp = first + 9 * 10_000_000
        probe.publishers["points"].publish(_cloud_without_z(100, missing_stamp))
        levels["missing z"] = probe.wait_status(missing_stamp)
        probe.publish("points", drive.scans[1], last)
        final = probe.wait_status(last)

    for name, status in levels.items():
        assert level_of(status) == 2, (name, status.message)
    assert "max_input_points" in levels["two million points"].message
    assert "missing field" in levels["missing z"].message
    assert probe.stamps("odometry") == [first, last], "no odometry for a bad message"
    assert probe.stamps("pose") == [last], "no pose for a bad message; the next good scan registers"
    assert level_of(final) == 0


def test_a_30hz_burst_drops_frames_instead_of_queueing_them(context, drive) -> None:
    stamps = [START_NS + k * 33_333_333 for k in range(45)]
    with running(context, **FAST) as (node, probe):
        for stamp in stamps:
            probe.publish("points", drive.scans[0], stamp)
            time.sleep(1.0 / 30.0)
        last = probe.wait_status(stamps[-1])
        time.sleep(1.0)
        processed = probe.stamps("odometry")

    values = values_of(last)
    received, dropped = int(values["frames_received"]), int(values["frames_dropped"])
    assert processed[-1] == stamps[-1], "the newest scan is processed, not a backlog of old ones"
    assert processed == sorted(processed) and len(processed) == int(values["frames_processed"])
    assert dropped > 0 and len(processed) + dropped == received
    assert len(processed) < len(stamps)


def test_rejections_publish_no_pose_then_error_and_reinitialise(context, drive) -> None:
    stamps = [stamp_of(drive, i) for i in range(5)]
    # learned mode: every registration fails the inlier gate, and no tracking falls back on
    with running(context, min_inliers=10**7, max_consecutive_rejections=2, tracking="learned", **FAST) as (node, probe):
        statuses = []
        for index, stamp in enumerate(stamps):
            probe.publish("points", drive.scans[index], stamp)
            statuses.append(probe.wait_status(stamp))

    assert [level_of(s) for s in statuses] == [0, 1, 2, 1, 1]
    assert "min_inliers" in statuses[1].message and "re-initialising" in statuses[2].message
    assert "re-initialised" in statuses[3].message
    assert probe.stamps("pose") == []
    assert probe.stamps("odometry") == [stamps[0], stamps[3]]


@pytest.mark.parametrize("use_sim_time", [False, True])
def test_qos_auto_follows_a_best_effort_publisher(context, drive, use_sim_time) -> None:
    """With use_sim_time and no /clock the check still runs (steady-clock timer)."""
    with running(context, input_reliability=ReliabilityPolicy.BEST_EFFORT, qos_reliability="auto",
                 use_sim_time=use_sim_time, **FAST) as (node, probe):
        subscription = node._inputs[0]
        assert wait_until(lambda: subscription.reliability == ReliabilityPolicy.BEST_EFFORT, 10.0)
        assert wait_until(lambda: probe.publishers["points"].get_subscription_count() > 0, 10.0)

        def delivered() -> bool:  # best effort: a sample that loses a fragment is dropped, so send until one arrives
            probe.publish("points", drive.scans[0], START_NS)
            return wait_until(lambda: probe.status_for(START_NS) is not None, 2.0)

        assert wait_until(delivered, WAIT_S), f"no diagnostics for {START_NS}"


def test_a_reliable_subscription_does_not_match_a_best_effort_publisher(context) -> None:
    with running(context, input_reliability=ReliabilityPolicy.BEST_EFFORT, **FAST) as (node, probe):
        time.sleep(1.0)
        assert probe.publishers["points"].get_subscription_count() == 0


def test_parameters_load_from_the_shipped_params_file(context) -> None:
    params_file = REPO / "config" / "register_node.yaml"
    values = yaml.safe_load(params_file.read_text())["dbenet_register"]["ros__parameters"]
    node = RegisterNode(context=context, cli_args=["--ros-args", "--params-file", str(params_file),
                                                   "-p", "descriptor:=fpfh"])
    try:
        for name, value in values.items():
            assert node.get_parameter(name).value == value, name
        assert node.config.descriptor.name == "fpfh", "-p after the params file overrides the preset"
        given = {name: value for name, value in values.items() if name != "preset"}
        assert node.parameters == node_parameters(values["preset"], {**given, "descriptor": "fpfh"})
        assert node.config.gates.max_translation == values["max_translation"]
        assert node.settings.mode == parameter_defaults(values["preset"])["mode"], "the YAML leaves mode to the code"
        voxel, depth = node.describe_parameters(["voxel_size", "qos_depth"])
        assert voxel.description and voxel.read_only and voxel.floating_point_range[0].from_value > 0
        assert depth.integer_range[0].from_value == 1 and depth.integer_range[0].to_value == 5
    finally:
        node.destroy_node()


@pytest.mark.parametrize(("name", "value"), [
    ("voxel_size", -1.0), ("qos_depth", 50), ("descriptor", "sift"), ("max_consecutive_rejections", 0),
    ("device", "tpu"), ("voxel_size", "abc"), ("base_to_sensor", [1.0, 0.0, 0.0]), ("base_to_sensor", [1, 0, 0, 0, 0, 0]),
    ("base_to_sensor", [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),  # an extrinsic to an unnamed base frame
])
def test_bad_parameters_refuse_to_start_with_an_error_naming_the_parameter(context, name, value) -> None:
    with pytest.raises((ParameterError, rclpy.exceptions.ParameterException), match=rf"\b{name}\b"):
        RegisterNode(context=context, parameter_overrides=[Parameter(name, value=value)])


def test_parameters_map_to_their_configuration_fields_and_back() -> None:
    """Every parameter's default is its dataclass field's; a value set comes back from the configuration."""
    outdoor = presets.preset("outdoor")
    assert node_parameters("outdoor", {}).registration == outdoor
    defaults = parameter_defaults("outdoor")
    assert defaults["ransac_distance"] == pytest.approx(outdoor.ransac_distance)
    assert defaults["max_points"] == 0 and defaults["max_range"] == outdoor.voxel.max_range
    assert defaults["max_consecutive_rejections"] == OdometryConfig().max_consecutive_rejections
    assert defaults["max_markers"] == OutputOptions().max_markers and defaults["base_to_sensor"] == [0.0] * 6
    coarse = parameter_defaults("indoor", voxel_size=0.05)
    assert coarse["ransac_distance"] == pytest.approx(presets.preset("indoor").ransac.distance_factor * 0.05)
    changed = {"voxel_size": 0.1, "ransac_distance": 0.3, "max_points": 5000, "max_consecutive_rejections": 3,
               "base_frame": "base_link", "base_to_sensor": [0.5, 0.0, 1.5, 0.0, 0.1, 3.0], "publish_tf": False,
               "qos_depth": 4, "mode": "pair", "threads": 1}
    parameters = node_parameters("indoor", changed)
    assert parameters.registration.ransac_distance == pytest.approx(0.3) and parameters.registration.voxel.max_points == 5000
    assert parameters.odometry.max_consecutive_rejections == 3 and parameters.outputs.tf is False
    expected, values = {**parameter_defaults("indoor", 0.1), **changed}, parameter_values(parameters)
    assert values.keys() == expected.keys() == PARAMETERS.keys()
    assert all(values[k] == (pytest.approx(v) if isinstance(v, float) else v) for k, v in expected.items())
    with pytest.raises(ParameterError, match="unknown parameter"):
        node_parameters("outdoor", {"voxel": 1.0})


def test_the_dbenet_descriptor_without_weights_refuses_to_start(context, tmp_path) -> None:
    missing = str(tmp_path / "no_such_model.safetensors")
    with pytest.raises(CheckpointError, match="not found"):
        RegisterNode(context=context, parameter_overrides=[Parameter("descriptor", value="dbenet"),
                                                           Parameter("model", value=missing)])


def test_the_large_data_profile_is_used_unless_the_user_chose_one() -> None:
    environment: dict[str, str] = {}
    profile = use_large_data_profile(environment)
    assert profile.name == "fastdds_large_data.xml" and profile.is_file()
    assert environment == {name: str(profile) for name in PROFILE_VARIABLES}
    chosen = {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my_profile.xml"}
    assert use_large_data_profile(chosen) is None and chosen == {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my_profile.xml"}
    segment = ElementTree.parse(profile).getroot().find(".//{*}transport_descriptor/{*}segment_size")
    assert int(segment.text) == 16 * 1024 * 1024


def test_the_launch_file_is_valid_python_with_a_launch_description() -> None:
    source = (REPO / "launch" / "register.launch.py").read_text()
    compile(source, "register.launch.py", "exec")
    assert "def generate_launch_description()" in source and 'executable="register_node"' in source


def test_the_worker_survives_a_failing_diagnostics_publisher(context, drive) -> None:
    with running(context, **FAST) as (node, probe):
        node.destroy_publisher(node._output_publishers["/diagnostics"])
        stamps = [stamp_of(drive, i) for i in range(2)]
        for index, stamp in enumerate(stamps):
            probe.publish("points", drive.scans[index], stamp)
            assert wait_until(lambda: node._processed == index + 1, WAIT_S), f"scan {index} not processed"
        assert wait_until(lambda: probe.stamps("odometry") == stamps, 5.0)
        assert node._worker.is_alive(), "publishing errors must not end the worker thread"


def test_a_model_that_does_not_load_exits_2_with_one_message_and_no_traceback(tmp_path) -> None:
    missing = tmp_path / "no_such_model.safetensors"
    completed = subprocess.run(
        [sys.executable, "-m", "dbenet_ros.register_node", "--ros-args", "-p", "descriptor:=dbenet",
         "-p", f"model:={missing}"],
        capture_output=True, text=True, timeout=120, cwd=REPO,
        env={**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID + 1)},
    )
    output = completed.stdout + completed.stderr
    assert completed.returncode == 2, output
    assert "Traceback" not in output and "cannot start" in output and str(missing) in output


def test_the_odometry_twist_is_expressed_in_the_child_frame() -> None:
    """A quarter turn left while moving 1 m along the previous x axis, in 0.5 s: in the current frame
    the velocity points along -y, and rotated back it gives the translation."""
    T_previous_current = np.eye(4)
    T_previous_current[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T_previous_current[:3, 3] = (1.0, 0.0, 0.0)
    covariance = np.diag([1.0, 4.0, 9.0, 0.1, 0.2, 0.3])
    twist, twist_covariance = twist_of(T_previous_current, covariance, 0.5)
    assert np.allclose(twist[:3], (0.0, -2.0, 0.0))
    assert np.allclose(T_previous_current[:3, :3] @ twist[:3] * 0.5, T_previous_current[:3, 3])
    assert np.allclose(twist[3:], (0.0, 0.0, math.pi))
    assert np.allclose(np.diag(twist_covariance), np.array([4.0, 1.0, 9.0, 0.2, 0.1, 0.3]) / 0.25)


def test_pair_mode_with_the_shipped_jump_gates_accepts_a_pair_30m_and_90deg_apart(context, drive) -> None:
    """The YAML's jump gates (5 m, 20 deg) are for the sequential prior; a pair has none. The target
    is the same street seen from 30 m away and turned 90 deg (the ranges are not cropped: the moved
    cloud has no sensor at its origin)."""
    params_file = REPO / "config" / "register_node.yaml"
    T_target_source = make_transform(Rotation.from_euler("z", 90, degrees=True).as_matrix(), (30.0, 0.0, 0.0))
    scan = drive.scans[0]
    source, target = scan[::2], transform_points(scan[1::2], T_target_source)
    node = RegisterNode(context=context, cli_args=[
        "--ros-args", "--params-file", str(params_file), "-p", "mode:=pair", "-p", "descriptor:=fpfh",
        "-p", "voxel_size:=0.5", "-p", "min_range:=0.0", "-p", "max_range:=.inf"])
    probe = Probe(context, ReliabilityPolicy.RELIABLE)
    try:
        assert node.config.gates.max_translation == 5.0 and node.config.gates.max_rotation_deg == 20.0
        with BackgroundSpinner([node, probe.node], context=context):
            inputs = [probe.publishers[topic] for topic in ("source_points", "target_points")]
            assert wait_until(lambda: all(p.get_subscription_count() > 0 for p in inputs), 10.0)
            assert wait_until(lambda: probe.recorder.subscriptions[list(OUTPUTS).index("pose")].get_publisher_count() > 0, 10.0)
            probe.publish("target_points", target, START_NS, "target_frame")
            probe.publish("source_points", source, START_NS, "source_frame")
            status = probe.wait_status(START_NS)
            assert wait_until(lambda: len(probe.outputs("pose")) == 1, 5.0), status.message
    finally:
        probe.node.destroy_node()
        node.destroy_node()
    assert level_of(status) == 0, status.message
    rotation_error, translation_error = transform_errors(pose_msg_to_matrix(probe.outputs("pose")[0].pose.pose),
                                                         T_target_source)
    assert translation_error < 0.02 and rotation_error < 0.15, (translation_error, rotation_error)  # 7.5 mm, 0.056 deg


BASE_TO_SENSOR = [1.2, -0.4, 1.8, 0.03, -0.05, math.pi / 2]  # x y z (m), roll pitch yaw (rad): yawed 90 deg


def test_sequential_odometry_is_the_base_pose_through_the_extrinsic(context, drive) -> None:
    """odom is the base at the first scan: T_odom_base_k = E T_s0_sk E^-1 with E = T_base_sensor,
    against the drive's exact sensor poses; the twist is the base's (the sensor looks along base +y)."""
    count = 6
    stamps = [stamp_of(drive, i) for i in range(count)]
    with running(context, base_frame="base_link", base_to_sensor=BASE_TO_SENSOR, **REFINED) as (node, probe):
        for index, stamp in enumerate(stamps):
            probe.publish("points", drive.scans[index], stamp)
            assert level_of(probe.wait_status(stamp)) == 0, probe.status_for(stamp).message
        assert wait_until(lambda: len(probe.outputs("odometry")) == count, 5.0)
        odometry = probe.outputs("odometry")

    E = transform_from_xyz_rpy(BASE_TO_SENSOR)
    sensor_truth = np.linalg.inv(drive.poses[0]) @ drive.poses[:count]
    assert all(msg.header.frame_id == "odom" and msg.child_frame_id == "base_link" for msg in odometry)
    for msg, truth in zip(odometry, sensor_truth):
        rotation_error, translation_error = transform_errors(pose_msg_to_matrix(msg.pose.pose), E @ truth @ np.linalg.inv(E))
        assert translation_error < 0.02 and rotation_error < 0.2, (translation_error, rotation_error)
    assert all(msg.twist.twist.linear.y > 1.0 and abs(msg.twist.twist.linear.x) < 0.5 for msg in odometry[1:])


def test_the_odometry_covariance_follows_the_extrinsic_by_the_adjoint() -> None:
    """Sample the sensor's motion from its covariance (a small motion on the left, sensor frame),
    move every sample to the base through the extrinsic and compare the base poses' spread (on the
    left, odom frame) with the published covariance."""
    rng = np.random.default_rng(0)
    motion = make_transform(Rotation.from_euler("zy", [10.0, 3.0], degrees=True).as_matrix(), (2.0, 0.3, 0.1))
    root = rng.normal(size=(6, 6)) * 1e-3
    covariance = root @ root.T + np.diag([4e-6, 1e-6, 9e-6, 1e-7, 2e-7, 1e-7])
    builder = OutputBuilder(OutputOptions(base_frame="base_link", base_to_sensor=tuple(BASE_TO_SENSOR), tf=False,
                                          markers=False))
    first = OdometryStep(np.eye(4), True, False, 0)
    step = OdometryStep(motion, True, False, 0, estimator="tracking", motion=motion, covariance=covariance)
    builder.odometry_step(first, np.zeros((0, 3)), START_NS, FRAME)
    published = builder.odometry_step(step, np.zeros((0, 3)), START_NS + 10**8, FRAME)[ODOMETRY]
    E = transform_from_xyz_rpy(BASE_TO_SENSOR)
    base = E @ motion @ invert_transform(E)
    samples = rng.multivariate_normal(np.zeros(6), covariance, size=20000)
    perturbations = np.tile(np.eye(4), (len(samples), 1, 1))
    perturbations[:, :3, :3] = Rotation.from_rotvec(samples[:, 3:]).as_matrix()
    perturbations[:, :3, 3] = samples[:, :3]
    moved = E @ perturbations @ motion @ invert_transform(E) @ invert_transform(base)
    deltas = np.concatenate([moved[:, :3, 3], Rotation.from_matrix(moved[:, :3, :3]).as_rotvec()], axis=1)
    expected = np.cov(deltas.T)
    got = np.reshape(published.pose.covariance, (6, 6))
    assert np.linalg.norm(got - expected) < 0.05 * np.linalg.norm(expected)
    assert np.linalg.norm(got - covariance) > 0.5 * np.linalg.norm(expected), "the lever arm changes the covariance"


def test_sigterm_stops_in_order_the_frame_in_progress_is_published(context, drive, monkeypatch, capfd) -> None:
    """``main()`` (this process, its real signal handling) gets a SIGTERM (what launch, systemd and
    docker send) while a scan registers (RANSAC held to its 1.5 s budget): it stops taking input,
    waits for the worker to publish that scan's outputs, then returns 0 with no error. (rclpy's own
    SIGTERM handler shuts the context down at once, under the worker.)"""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    for name in PROFILE_VARIABLES:
        monkeypatch.delenv(name, raising=False)  # main() sets them; undone after the test
    probe = Probe(context, ReliabilityPolicy.RELIABLE)
    first, second = stamp_of(drive, 0), stamp_of(drive, 1)
    outcome: dict[str, object] = {}

    def feed_then_interrupt() -> None:
        try:
            with BackgroundSpinner([probe.node], context=context):
                assert wait_until(lambda: probe.publishers["points"].get_subscription_count() > 0, 30.0)
                assert wait_until(lambda: probe.recorder.subscriptions[list(OUTPUTS).index("/diagnostics")]
                                  .get_publisher_count() > 0, 10.0)
                probe.publish("points", drive.scans[0], first)
                probe.wait_status(first)
                probe.publish("points", drive.scans[1], second)
                time.sleep(0.5)  # the worker is in RANSAC now
                os.kill(os.getpid(), signal.SIGTERM)
                outcome["published"] = wait_until(lambda: probe.status_for(second) is not None, 10.0)
        except BaseException as err:  # noqa: BLE001 - reported below; main() must not wait forever
            outcome["error"] = err
            os.kill(os.getpid(), signal.SIGTERM)

    feeder = threading.Thread(target=feed_then_interrupt)
    feeder.start()
    code = main(["--ros-args", "-p", "descriptor:=fpfh", "-p", "voxel_size:=0.5", "-p", "tracking:=learned",
                 "-p", "ransac_confidence:=1.0", "-p", "ransac_max_iterations:=100000000",
                 "-p", "ransac_time_budget:=1.5", "-p", "refine:=none"])
    feeder.join(30.0)
    probe.node.destroy_node()
    output = capfd.readouterr()
    output = output.out + output.err
    assert "error" not in outcome, outcome.get("error")
    assert code == 0 and outcome["published"], output
    assert "ERROR" not in output and "stopped" in output, output
    assert level_of(probe.status_for(second)) == 0, probe.status_for(second).message

pytestmark = pytest.mark.ros  # rclpy over DDS or a colcon build: `pytest -m "not ros"` leaves these out
