"""dbenet_core.odometry with tracking 'learned' (every scan registered globally) on a synthetic
terrain drive: tracking, re-initialisation, stamped priors."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.config import GateConfig, OdometryConfig, RefineConfig
from dbenet_core.geometry import invert_transform, make_transform, transform_errors, transform_points
from dbenet_core.odometry import Odometry

from terrain import fpfh_config, synthetic_terrain


LEARNED = OdometryConfig(tracking="learned")


def _drive(frames: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Scans of the terrain from poses moving 0.15 m and 3 degrees per frame: (scans, T_odom_base poses)."""
    step = make_transform(Rotation.from_euler("z", 3.0, degrees=True).as_matrix(), [0.15, 0.05, 0.0])
    poses = [np.linalg.matrix_power(step, index) for index in range(frames)]
    scans = [transform_points(synthetic_terrain(sample_seed=10 + index), invert_transform(pose)) for index, pose in enumerate(poses)]
    return scans, poses


def test_odometry_tracks_a_drive():
    scans, poses = _drive(3)
    odometry = Odometry(fpfh_config(refine=RefineConfig(method="point_to_plane")), LEARNED)
    steps = [odometry.register_frame(scan) for scan in scans]
    assert steps[0].result is None and steps[0].accepted and not steps[0].reinitialized
    assert all(step.accepted and step.result is not None and step.estimator == "learned" for step in steps[1:])
    rotation_error, translation_error = transform_errors(odometry.pose, poses[-1])
    assert rotation_error < 0.5 and translation_error < 0.02
    odometry.reset()
    assert np.array_equal(odometry.pose, np.eye(4))


def test_odometry_reinitialises_after_consecutive_rejections():
    scans, _ = _drive(2)
    odometry = Odometry(fpfh_config(gates=GateConfig(min_inliers=10**6)),
                        OdometryConfig(tracking="learned", max_consecutive_rejections=2))
    steps = [odometry.register_frame(scan) for scan in (scans[0], scans[1], scans[1], scans[1])]
    assert [step.accepted for step in steps] == [True, False, False, False]
    assert [step.consecutive_rejections for step in steps] == [0, 1, 2, 0]
    assert steps[3].reinitialized and steps[3].result is None
    assert "min_inliers" in steps[1].result.reason
    assert all(np.array_equal(step.pose, np.eye(4)) for step in steps)


def test_stamped_frames_stretch_the_motion_prior_over_dropped_frames():
    scans, poses = _drive(6)
    # One frame moves 0.16 m and 3 deg: the gates pass one frame's deviation from the prior
    # (the first registration's prior is the identity), not two.
    config = fpfh_config(refine=RefineConfig(method="point_to_plane"),
                         gates=GateConfig(max_translation=0.25, max_rotation_deg=4.5))
    frames = [0, 1, 2, 5]  # frames 3 and 4 dropped: the last motion is three one-frame motions
    stamped, counted = Odometry(config, LEARNED), Odometry(config, LEARNED)
    stamped_steps = [stamped.register_frame(scans[i], stamp_s=0.1 * i) for i in frames]
    counted_steps = [counted.register_frame(scans[i]) for i in frames]
    assert all(step.accepted for step in stamped_steps)
    rotation_error, translation_error = transform_errors(stamped.pose, poses[5])
    assert rotation_error < 0.5 and translation_error < 0.02
    assert [step.accepted for step in counted_steps] == [True, True, True, False], \
        "without stamps the prior is one frame's motion, and the jump gate refuses the triple step"
    assert "max_" in counted_steps[3].result.reason
    rewound = Odometry(config, LEARNED)  # a stamp that does not advance (a looping bag) is refused, counted
    rewound_steps = [rewound.register_frame(scans[i], stamp_s=s) for i, s in zip(frames[:3], (5.0, 5.1, 5.1))]
    assert [step.accepted for step in rewound_steps] == [True, True, False]
    assert rewound_steps[2].refused and "does not advance" in rewound_steps[2].reason and rewound.refused_stamps == 1
