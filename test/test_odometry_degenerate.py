"""Degenerate places (issue 27 item 4), with truth: a corridor, open ground and a tunnel with a few
features, through the per-scan step of node and replay. The sensor accelerates at 1 m/s^2, so the
constant-velocity prior is wrong along the unconstrained axis: on every scan the WARN is raised and
the published 2-sigma covers the true position error. A control without degeneracy handling
(``min_information_share=0``) shows the corridor's published covariance is then far too small."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from dbenet_core.config import DescriptorConfig, OdometryConfig
from dbenet_core.geometry import invert_transform, skew
from dbenet_core.presets import preset
from dbenet_core.synthetic import generate_degenerate
from dbenet_ros.outputs import ODOMETRY, OutputOptions
from dbenet_ros.sequential import SequentialStep

SCANS, RATE_HZ, SPEED, ACCELERATION = 30, 10.0, 5.0, 1.0
NOISE_M = 0.01  # what the position error may exceed 2-sigma by (the scans' range noise)


def run(kind: str, odometry: OdometryConfig, **motion) -> tuple[list, list[np.ndarray], np.ndarray]:
    """Reports, published position covariances (3x3, odom) and true poses T_odom_sensor of one sequence."""
    drive = generate_degenerate(kind, SCANS, RATE_HZ, SPEED, acceleration=ACCELERATION, **motion)
    config = preset("outdoor").replace(descriptor=DescriptorConfig(name="fpfh", threads=1))
    step = SequentialStep.offline(config, odometry, OutputOptions(), get_typestore(Stores.ROS2_JAZZY))
    reports, covariances = [], []
    for scan, stamp in zip(drive.scans, drive.times):
        report = step.process(scan[:, :3], int(round(stamp * 1e9)), "lidar")
        message = report.messages[ODOMETRY]
        covariance = np.asarray(message.pose.covariance).reshape(6, 6)
        position = np.array([message.pose.pose.position.x, message.pose.pose.position.y, message.pose.pose.position.z])
        jacobian = np.hstack([np.eye(3), -skew(position)])  # a left perturbation (rho, phi) moves p by rho + phi x p
        reports.append(report)
        covariances.append(jacobian @ covariance @ jacobian.T)
    step.close()
    return reports, covariances, np.array([invert_transform(drive.poses[0]) @ pose for pose in drive.poses])


def shortfalls(reports, covariances, truth) -> np.ndarray:
    """Per scan, the largest (|position error| - 2 sigma) over the odom axes (m; <= 0: covered)."""
    values = []
    for report, covariance, pose in zip(reports, covariances, truth):
        error = np.abs(report.step.pose[:3, 3] - pose[:3, 3])
        values.append(float(np.max(error - 2.0 * np.sqrt(np.diag(covariance)))))
    return np.array(values)


@pytest.mark.parametrize("kind, motion", [("corridor", {}), ("ground", {"yaw_rate_deg": 10.0}), ("tunnel", {})])
def test_degenerate_places_warn_and_the_published_two_sigma_covers_the_error(kind, motion):
    reports, covariances, truth = run(kind, OdometryConfig(), **motion)
    steps = [report.step for report in reports]
    assert all(step.accepted for step in steps), [step.reason for step in steps if not step.accepted]
    blind = [step for step in steps[1:] if step.estimator == "tracking"]
    assert len(blind) >= SCANS - 3, [step.estimator for step in steps]
    for report in reports[1:]:
        if report.step.estimator == "tracking":
            assert report.level == "WARN" and any("degenerate geometry" in w for w in report.step.warnings), report.text
    final_error = np.linalg.norm(steps[-1].pose[:3, 3] - truth[-1][:3, 3])
    assert final_error > 0.5, "the hostile case: the prior's velocity is wrong along the unconstrained axis"
    worst = shortfalls(reports, covariances, truth)
    assert worst.max() <= NOISE_M, f"scan {int(worst.argmax())}: 2-sigma short by {worst.max():.2f} m"


def test_without_degeneracy_handling_the_corridor_publishes_a_covariance_smaller_than_its_error():
    reports, covariances, truth = run("corridor", OdometryConfig(min_information_share=0.0))
    assert not any("degenerate geometry" in w for report in reports for w in report.step.warnings)
    assert shortfalls(reports, covariances, truth).max() > 0.5
