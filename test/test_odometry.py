"""Hybrid odometry (issue 18) and the stream rules (issue 17 items 8-10) on a synthetic street
drive at 10 Hz, with the FPFH descriptor (no network weights) as the learned registration:
a kidnap and a 2 s gap recover within 3 scans, a keyframe check that disagrees is a WARN and
corrects the pose, stamps that do not advance are refused, a new frame_id re-initialises."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core.config import DescriptorConfig, OdometryConfig
from dbenet_core.geometry import invert_transform, make_transform, motion_magnitude, transform_points
from dbenet_core.odometry import Odometry
from dbenet_core.presets import preset
from dbenet_core.synthetic import generate_drive
from dbenet_ros.outputs import step_status

KIDNAP = make_transform(Rotation.from_euler("z", 90.0, degrees=True).as_matrix(), [20.0, 0.0, 0.0])
# Issue 18's target: within 3 scans of a fault, the pose relative to the last good one is right to
# 0.3 m / 1 deg.
RECOVERED_M, RECOVERED_DEG = 0.3, 1.0


@pytest.fixture(scope="module")
def drive():
    """28 scans [N, 3] of a street drive at 10 Hz (about 1 m apart), their poses T_world_sensor and stamps (s)."""
    street = generate_drive(28, seed=1, azimuth_resolution_deg=0.4)
    return [scan[:, :3] for scan in street.scans], street.poses, street.times


def config():
    return preset("outdoor").replace(descriptor=DescriptorConfig(name="fpfh", threads=1))


def relative_error(steps, truth, good: int, index: int) -> tuple[float, float]:
    """(m, deg) error of the motion from scan ``good`` to scan ``index`` (positions in the lists)."""
    estimate = invert_transform(steps[good].pose) @ steps[index].pose
    rotation_deg, translation = motion_magnitude(invert_transform(estimate) @ invert_transform(truth[good]) @ truth[index])
    return translation, rotation_deg


def test_hybrid_tracks_and_recovers_from_a_kidnap_within_three_scans(drive):
    scans, poses, times = drive
    scans, truth = list(scans[:9]), list(poses[:9])
    for index in range(6, 9):  # from scan 6 on the sensor is 20 m and 90 deg away: a jump in the data
        scans[index] = transform_points(scans[index], invert_transform(KIDNAP))
        truth[index] = truth[index] @ KIDNAP
    odometry = Odometry(config(), OdometryConfig())
    steps = [odometry.register_frame(scan, float(stamp), "velo") for scan, stamp in zip(scans, times)]
    assert [step.estimator for step in steps[:6]] == [None, "learned", "tracking", "tracking", "tracking", "tracking"]
    for index in range(1, 6):
        translation, rotation_deg = relative_error(steps, truth, 0, index)
        assert translation < 0.05 and rotation_deg < 0.2, f"scan {index}: {translation:.3f} m, {rotation_deg:.3f} deg"
    assert steps[6].tracking is not None and steps[6].tracking.reason is not None, "tracking must notice the jump"
    recovered = [index for index in range(6, 9) if all(e < limit for e, limit in zip(
        relative_error(steps, truth, 5, index), (RECOVERED_M, RECOVERED_DEG)))]
    assert recovered and recovered[0] <= 8, [relative_error(steps, truth, 5, index) for index in range(6, 9)]
    assert any("recovered by the learned registration" in warning for step in steps[6:] for warning in step.warnings)
    first = next(index for index in range(6, 9) if steps[index].estimator == "learned" and steps[index].accepted)
    assert all(step.estimator == "tracking" for step in steps[first + 1:]), "tracking resumes after the recovery"


def test_a_two_second_gap_is_tracked_across_checked_at_once_and_right_within_three_scans(drive):
    scans, poses, times = drive
    kept = [0, 1, 2, 3, 24, 25, 26]  # scans 4-23 missing: 2 s, about 20 m, 21 periods of the stream
    odometry = Odometry(config(), OdometryConfig())
    steps = [odometry.register_frame(scans[i], float(times[i]), "velo") for i in kept]
    truth = [poses[i] for i in kept]
    assert steps[4].accepted, steps[4].reason
    assert any("gap of 2.10 s (21.0 periods of 0.100 s" in warning for warning in steps[4].warnings)
    assert step_status(steps[4], 5)[0] == "WARN"
    # the motion extrapolated over the gap seeds tracking (no global registration for a scan that
    # tracking can place), and the learned registration checks the scan at once
    assert steps[4].estimator == "tracking"
    assert steps[4].check is not None and steps[4].check != steps[3].check, "a keyframe check right after the gap"
    for index in range(4, 7):
        translation, rotation_deg = relative_error(steps, truth, 3, index)
        assert translation < RECOVERED_M and rotation_deg < RECOVERED_DEG, f"{index}: {translation:.3f} m"
    assert [step.estimator for step in steps[5:]] == ["tracking", "tracking"], "tracking resumes after the gap"


def test_a_keyframe_check_that_disagrees_warns_and_corrects_the_pose(drive):
    scans, poses, times = drive
    # Keyframes every 2 m; a tolerance of 0 makes every measurable disagreement a correction.
    strict = OdometryConfig(keyframe_distance=2.0, check_tolerance=0.0, check_tolerance_deg=0.0)
    lenient = dataclasses.replace(strict, check_tolerance=0.3, check_tolerance_deg=1.0)
    outcomes = {}
    for name, odometry_config in (("strict", strict), ("lenient", lenient)):
        odometry = Odometry(config(), odometry_config)
        outcomes[name] = [odometry.register_frame(scans[i], float(times[i]), "velo") for i in range(6)]
    warned = [step for step in outcomes["strict"] if any("check disagreed" in w for w in step.warnings)]
    assert warned, [step.check for step in outcomes["strict"]]
    assert all(step_status(step, 5)[0] == "WARN" for step in warned)
    assert all(step.check is None or step.check.startswith("check agreed") for step in outcomes["lenient"])
    assert not any(step.warnings for step in outcomes["lenient"])


@pytest.mark.parametrize("tracking", ["hybrid", "learned"])
def test_stamps_that_do_not_advance_are_refused_and_a_new_frame_id_reinitialises(drive, tracking):
    scans, _, times = drive
    odometry = Odometry(config(), OdometryConfig(tracking=tracking))
    first = odometry.register_frame(scans[0], 1.0, "velo")
    second = odometry.register_frame(scans[1], 1.1, "velo")
    repeated = odometry.register_frame(scans[2], 1.1, "velo")
    backwards = odometry.register_frame(scans[2], 1.05, "velo")
    assert first.accepted and second.accepted
    assert repeated.refused and backwards.refused and odometry.refused_stamps == 2
    assert np.array_equal(backwards.pose, second.pose), "a refused scan leaves the state as it was"
    assert step_status(backwards, 5)[0] == "WARN" and "does not advance" in backwards.reason
    renamed = odometry.register_frame(scans[2], 1.2, "other_lidar")
    assert renamed.reinitialized and any("frame_id changed" in w for w in renamed.warnings)
    assert np.array_equal(renamed.pose, second.pose), "the new segment continues from the last pose"
