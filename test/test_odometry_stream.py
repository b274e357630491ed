"""The odometry on a robot's stream (issue 27): the same drive at 2, 10 and 20 Hz tracks alike, a
hand's turns of up to 45 degrees between scans are tracked, a stream whose stamps stop advancing
re-initialises with a WARN instead of refusing for ever, and poses and priors stay on SE(3) however
many steps are composed. FPFH is the learned registration (no network weights needed)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import DescriptorConfig, OdometryConfig
from dbenet_core.evaluation.metrics import absolute_trajectory_error
from dbenet_core.geometry import invert_transform, make_transform, motion_magnitude, project_se3, transform_points
from dbenet_core.odometry import Odometry
from dbenet_core.odometry.motion import MotionModel
from dbenet_core.presets import preset
from dbenet_core.synthetic import SpinningLidar, generate_drive
from dbenet_core.synthetic.sensors import Raycaster
from dbenet_ros.outputs import step_status

SECONDS = 3.0
# The drive's ATE at every rate, and how far apart the rates' ATEs may be (m).
ATE_LIMIT_M, ATE_SPREAD_M = 0.05, 0.03
# A hand's yaw between scans (deg) and its steps (m), 0.5 s apart: turns that a constant-velocity
# prior misses by up to 45 degrees.
HAND_YAWS_DEG = [5.0, 25.0, 45.0, -10.0, 30.0, -45.0, 0.0, 40.0, 15.0, -30.0, 45.0, 5.0]
HAND_STEP_M = [0.4, 0.3, 0.5, 0.4, 0.2, 0.5, 0.4, 0.3, 0.5, 0.4, 0.3, 0.4]


def fpfh_outdoor():
    return preset("outdoor").replace(descriptor=DescriptorConfig(name="fpfh", threads=1))


def run(scans, stamps, odometry: OdometryConfig | None = None) -> list:
    odometry_ = Odometry(fpfh_outdoor(), odometry or OdometryConfig())
    return [odometry_.register_frame(scan, float(stamp), "lidar") for scan, stamp in zip(scans, stamps)]


@pytest.fixture(scope="module")
def rates():
    """{rate: (scans, stamps, truth)} of the same 3 s drive at 2, 10 and 20 Hz."""
    drives = {}
    for rate in (2.0, 10.0, 20.0):
        drive = generate_drive(int(SECONDS * rate) + 1, seed=5, rate_hz=rate, azimuth_resolution_deg=0.4)
        drives[rate] = ([scan[:, :3] for scan in drive.scans], drive.times,
                        np.array([invert_transform(drive.poses[0]) @ pose for pose in drive.poses]))
    return drives


def test_the_same_drive_at_2_10_and_20_hz_tracks_with_the_same_accuracy(rates):
    ends = [truth[-1][:3, 3] for _, _, truth in rates.values()]
    assert max(np.linalg.norm(end - ends[0]) for end in ends) < 0.01, "the same trajectory at every rate"
    errors = {}
    for rate, (scans, stamps, truth) in rates.items():
        steps = run(scans, stamps)
        assert all(step.accepted for step in steps), (rate, [step.reason for step in steps])
        assert not any("gap" in w for step in steps for w in step.warnings), f"{rate} Hz: no scan is a gap"
        tracked = sum(step.estimator == "tracking" for step in steps[1:])
        assert tracked >= 0.9 * (len(steps) - 1) - 1, (rate, [step.estimator for step in steps])
        errors[rate] = absolute_trajectory_error(np.array([step.pose for step in steps]), truth).rmse
    assert max(errors.values()) < ATE_LIMIT_M, errors
    assert max(errors.values()) - min(errors.values()) < ATE_SPREAD_M, errors


def test_dropped_scans_at_10_hz_are_tracked_across_not_registered_globally(rates):
    scans, stamps, truth = rates[10.0]
    kept = [0, 1, 2, 3, 4, 5, *range(17, 31)]  # 1.2 s dropped, as while a learned registration ran in the node
    steps = run([scans[i] for i in kept], stamps[kept])
    assert steps[6].estimator == "tracking" and any("gap" in w for w in steps[6].warnings)
    assert all(step.estimator == "tracking" for step in steps[2:]), [step.estimator for step in steps]
    assert absolute_trajectory_error(np.array([step.pose for step in steps]), truth[kept]).rmse < ATE_LIMIT_M


@pytest.fixture(scope="module")
def hand():
    """Scans (sensor frames) of a street seen from a hand that walks and turns, its stamps and poses."""
    street = generate_drive(1, seed=2)
    poses = [street.poses[0]]
    for yaw, step in zip(HAND_YAWS_DEG, HAND_STEP_M):
        poses.append(poses[-1] @ make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), [step, 0, 0]))
    lidar = SpinningLidar(num_beams=32, elevation_max_deg=15.0, elevation_min_deg=-25.0, azimuth_resolution_deg=0.4,
                          max_range=50.0)
    raycaster, rng = Raycaster(street.mesh), np.random.default_rng(0)
    scans = [lidar.scan(raycaster, pose, rng)[:, :3] for pose in poses]
    return scans, 0.5 * np.arange(len(poses)), np.array([invert_transform(poses[0]) @ pose for pose in poses])


def test_a_hands_turns_of_45_degrees_between_scans_are_tracked(hand):
    scans, stamps, truth = hand
    steps = run(scans, stamps)
    assert all(step.accepted for step in steps), [step.reason for step in steps]
    estimators = [step.estimator for step in steps[1:]]
    assert estimators.count("tracking") >= len(estimators) - 2, estimators
    for index, (step, pose) in enumerate(zip(steps, truth)):
        rotation_deg, translation = motion_magnitude(invert_transform(pose) @ step.pose)
        assert translation < 0.1 and rotation_deg < 0.5, (index, translation, rotation_deg)


def test_a_fixed_jump_gate_would_refuse_the_hands_turns(hand):
    """The control: tracking alone, judged by a fixed 5 degree gate, refuses most of these scans."""
    scans, stamps, _ = hand
    steps = run(scans, stamps, OdometryConfig(jump_sigmas=1e-3, check_tolerance=0.0, check_tolerance_deg=0.0))
    refused = [step for step in steps[1:] if step.tracking is not None and step.tracking.reason is not None
               and "tracking jump" in step.tracking.reason]
    assert len(refused) >= 3, [step.tracking.reason if step.tracking else None for step in steps]


def test_stamps_that_stop_advancing_reinitialise_with_a_warn_after_max_consecutive_rejections(rates):
    scans, stamps, _ = rates[10.0]
    odometry = Odometry(fpfh_outdoor(), OdometryConfig(max_consecutive_rejections=3))
    first = [odometry.register_frame(scans[i], 100.0 + stamps[i], "lidar") for i in range(4)]
    looped = [odometry.register_frame(scans[i], stamps[i], "lidar") for i in range(6)]  # the bag starts again
    assert all(step.accepted for step in first)
    assert [step.refused for step in looped] == [True, True, True, False, False, False]
    restart = looped[3]
    assert restart.reinitialized and any("did not advance" in w for w in restart.warnings)
    assert step_status(restart, 3)[0] == "WARN"
    assert all(step.accepted for step in looped[4:]), [step.reason for step in looped[4:]]


def test_a_hundred_thousand_noisy_compositions_stay_rigid():
    rng = np.random.default_rng(0)
    pose, raw = np.eye(4), np.eye(4)
    for _ in range(100_000):
        step = make_transform(Rotation.from_rotvec(rng.normal(scale=0.05, size=3)).as_matrix(), rng.normal(size=3))
        step[:3, :3] += rng.normal(scale=1e-6, size=(3, 3))  # a registration's rotation, orthonormal to ~1e-6
        pose, raw = project_se3(pose @ step), raw @ step
    assert np.abs(pose[:3, :3].T @ pose[:3, :3] - np.eye(3)).max() < 1e-12
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0, abs=1e-12) and np.array_equal(pose[3], [0, 0, 0, 1])
    assert not np.abs(raw[:3, :3].T @ raw[:3, :3] - np.eye(3)).max() < 1e-4, "unprojected, the product drifts"


def test_the_prior_stays_rigid_whatever_motion_it_is_fed():
    motion_model = MotionModel(OdometryConfig())
    motion = make_transform(Rotation.from_euler("z", 10.0, degrees=True).as_matrix(), [1.0, 0.0, 0.0])
    motion[:3, :3] *= 1.001  # not a rotation
    motion_model.observe(0.0)
    motion_model.pose_stamp = 0.0
    motion_model.update(motion, 0.1, velocity=True, rejections=0)
    motion_model.observe(0.1)
    prior = motion_model.prior(0.25, 0).motion
    assert np.abs(prior[:3, :3].T @ prior[:3, :3] - np.eye(3)).max() < 1e-12
    assert motion_magnitude(prior)[1] == pytest.approx(1.5, rel=1e-3), "extrapolated over 1.5 periods"


def test_the_jump_gate_follows_the_observed_departures_and_widens_with_the_time_elapsed():
    motion_model = MotionModel(OdometryConfig(max_correction=1.0, max_correction_deg=5.0, jump_sigmas=3.0))
    assert motion_model.jump_gate(1.0) == (1.0, 5.0), "the floors before any departure was seen"
    for yaw in (10.0, 20.0, 30.0):  # a hand's departures from the constant-velocity prior, one period each
        motion_model.record(make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), [0.2, 0, 0]), 1.0)
    rms_deg = np.sqrt((10.0**2 + 20.0**2 + 30.0**2) / 3.0)
    translation_m, rotation_deg = motion_model.jump_gate(1.0)
    assert rotation_deg == pytest.approx(3.0 * rms_deg) and translation_m == 1.0
    assert motion_model.jump_gate(4.0) == pytest.approx((4.0, 4.0 * 3.0 * rms_deg)), "four periods: four times"
    motion_model.record(make_transform(np.eye(3), [8.0, 0, 0]), 2.0)  # 8 m over two periods: 4 m a period
    assert motion_model.jump_gate(1.0)[0] == pytest.approx(3.0 * np.sqrt((3 * 0.2**2 + 4.0**2) / 4.0))


def test_an_unpublishable_pose_of_the_odometry_is_its_own_error_not_input_refused_and_it_reinitialises(rates):
    from rosbags.typesys import Stores, get_typestore

    from dbenet_core.errors import InputError
    from dbenet_ros.outputs import OutputBuilder, OutputOptions
    from dbenet_ros.sequential import OdometryStateError, SequentialStep

    class Drifting(Odometry):
        """Issue 27's state bug: the published rotation has left SO(3)."""

        def register_frame(self, *args, **kwargs):
            step = super().register_frame(*args, **kwargs)
            step.pose = step.pose.copy()
            step.pose[:3, :3] *= 1.01
            return step

    scans, stamps, _ = rates[10.0]
    odometry = Drifting(fpfh_outdoor(), OdometryConfig())
    sequential = SequentialStep(odometry, OutputBuilder(OutputOptions(), get_typestore(Stores.ROS2_JAZZY)))
    with pytest.raises(OdometryStateError, match="own pose could not be published") as raised:
        sequential.process(scans[0], int(stamps[0] * 1e9), "lidar")
    assert not isinstance(raised.value, InputError), "the input was fine: not 'input refused'"
    assert Odometry.register_frame(odometry, scans[1], float(stamps[1]), "lidar").reinitialized
