"""LiDAR training augmentation: a full yaw plus a tilt of a few degrees, never more."""

import numpy as np

from dbenet_core.datasets.training_pairs import LIDAR_TILT_DEG, AugmentConfig, _random_rotation


def test_lidar_augmentation_tilts_the_vertical_by_at_most_the_tilt_limit():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(100, 3))
    augment = AugmentConfig.outdoor()
    tilts, yaws = [], []
    for _ in range(200):
        R = _random_rotation(points, augment.rotation, augment.max_rotation_deg, rng, augment.max_tilt_deg)[:3, :3]
        tilts.append(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))
        yaws.append(np.degrees(np.arctan2(R[1, 0], R[0, 0])) % 360.0)
    assert max(tilts) <= LIDAR_TILT_DEG + 1e-9 and max(tilts) > 0.5 * LIDAR_TILT_DEG
    assert max(yaws) - min(yaws) > 300.0


def test_indoor_augmentation_has_no_tilt_limit():
    rng = np.random.default_rng(0)
    augment = AugmentConfig.indoor()
    tilts = [np.degrees(np.arccos(np.clip(_random_rotation(np.zeros((3, 3)), augment.rotation, augment.max_rotation_deg,
                                                           rng, augment.max_tilt_deg)[2, 2], -1, 1))) for _ in range(200)]
    assert max(tilts) > 90.0
