"""The odometry's composition of relative motions: a drive whose yaw and pitch steps vary, seen
at exact poses, against those poses (T_odom_k = T_odom_{k-1} @ T_{k-1}_k). A constant step, or a
straight drive, cannot tell ``pose @ T`` from ``T @ pose``.

Every scan holds the same synthetic street points (ray-cast from all the poses, 0.3 m apart, within 40 m), in
its own sensor frame, so that the registrations are right to millimetres and the test measures the
composition: the largest error over the drive was 3 mm / 0.015 deg (learned, 10 steps) and
5 mm / 0.013 deg (hybrid); composing ``T @ pose`` instead (in a copy of
odometry.py) puts scan 2 0.13 m off in both modes.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbenet_core import Odometry
from dbenet_core.config import DescriptorConfig, OdometryConfig
from dbenet_core.geometry import invert_transform, make_transform, transform_points
from dbenet_core.pointcloud import voxel_downsample
from dbenet_core.presets import preset
from dbenet_core.synthetic import SpinningLidar, generate_drive
from dbenet_core.synthetic.sensors import Raycaster

# Steps between scans, in the previous sensor frame: forward metres, yaw and pitch degrees.
FORWARD_M = [1.0, 1.4, 0.8, 1.2, 1.5, 0.9]
YAW_DEG = [2.0, -4.0, 6.0, 0.0, -3.0, 8.0]
PITCH_DEG = [1.0, -2.0, 0.0, 2.5, -1.5, 1.0]
POSITION_TOLERANCE_M = 0.02
ROTATION_TOLERANCE_DEG = 0.1
SCENE_RADIUS_M = 40.0  # the street points kept around scan 0 (the drive spans 7 m)


def step_transforms() -> list[np.ndarray]:
    """T_{k-1}_k of each step (metres, sensor frames)."""
    return [make_transform(Rotation.from_euler("zy", [yaw, pitch], degrees=True).as_matrix(), [forward, 0.0, 0.0])
            for forward, yaw, pitch in zip(FORWARD_M, YAW_DEG, PITCH_DEG)]


@pytest.fixture(scope="module")
def varying_drive():
    """Scans [N, 3] (sensor frames) of the same street points, at exact poses T_odom_sensor (scan 0 at the origin)."""
    street = generate_drive(num_scans=1, seed=3)
    start = street.poses[0]
    poses = [np.eye(4)]
    for step in step_transforms():
        poses.append(poses[-1] @ step)
    lidar = SpinningLidar(azimuth_resolution_deg=0.36, range_noise=0.0, dropout=0.0)
    raycaster, rng = Raycaster(street.mesh), np.random.default_rng(0)
    seen = np.concatenate([transform_points(lidar.scan(raycaster, start @ pose, rng)[:, :3], pose) for pose in poses])
    points = np.asarray(voxel_downsample(seen, 0.3).points)
    points = points[np.linalg.norm(points, axis=1) < SCENE_RADIUS_M]
    return [transform_points(points, invert_transform(pose)) for pose in poses], np.array(poses)


@pytest.mark.parametrize("tracking", ["learned", "hybrid"])
def test_odometry_composes_varying_steps_into_the_exact_poses(varying_drive, tracking, one_torch_thread):
    scans, truth = varying_drive
    config = preset("outdoor").replace(descriptor=DescriptorConfig(name="fpfh", threads=1))
    odometry = Odometry(config, OdometryConfig(tracking=tracking))
    steps = [odometry.register_frame(scan, stamp_s=0.1 * index) for index, scan in enumerate(scans)]
    assert all(step.accepted for step in steps), [step.reason for step in steps if not step.accepted]
    for index, (step, pose) in enumerate(zip(steps, truth)):
        error = invert_transform(pose) @ step.pose
        position_error = np.linalg.norm(error[:3, 3])
        rotation_error = np.degrees(np.linalg.norm(Rotation.from_matrix(error[:3, :3]).as_rotvec()))
        assert position_error < POSITION_TOLERANCE_M, f"scan {index}: position off by {position_error:.3f} m"
        assert rotation_error < ROTATION_TOLERANCE_DEG, f"scan {index}: rotation off by {rotation_error:.3f} deg"
