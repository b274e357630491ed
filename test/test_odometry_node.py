"""dbenet_register's hybrid odometry over real rclpy and DDS: tracking publishes every scan, the
keyframe checks run on a worker thread, and a check that disagrees with the tracker is a WARN on
/diagnostics (issue 18)."""

from __future__ import annotations

import time

import pytest

from test_node import FAST, context, drive, level_of, running, stamp_of, values_of  # noqa: F401 - fixtures

# Keyframes every 2 m and a tolerance of 0: every check that measures any disagreement corrects.
STRICT_CHECKS = {"tracking": "hybrid", "keyframe_distance": 2.0, "check_tolerance": 0.0, "check_tolerance_deg": 0.0}
CHECK_WAIT_S = 0.5  # between scans, so that a check (about 1 s with FPFH here) finishes during the drive


def test_hybrid_node_tracks_every_scan_and_warns_when_a_check_disagrees(context, drive) -> None:  # noqa: F811
    stamps = [stamp_of(drive, index) for index in range(10)]
    with running(context, **FAST, **STRICT_CHECKS) as (node, probe):
        statuses = []
        for index, stamp in enumerate(stamps):
            probe.publish("points", drive.scans[index], stamp)
            statuses.append(probe.wait_status(stamp))
            time.sleep(CHECK_WAIT_S)
        published = probe.stamps("odometry")

    assert published == stamps, "every scan gets a pose"
    estimators = [values_of(status)["estimator"] for status in statuses]
    assert estimators[:2] == ["none", "learned"] and set(estimators[2:]) == {"tracking"}
    warned = [status for status in statuses if "check disagreed" in status.message]
    assert warned and all(level_of(status) == 1 for status in warned), [s.message for s in statuses]
    assert "check disagreed" in values_of(statuses[-1])["last_check"]

pytestmark = pytest.mark.ros  # rclpy over DDS or a colcon build: `pytest -m "not ros"` leaves these out
