"""Degenerate LiDAR scenes (dbenet_core.synthetic.degenerate): scans in the sensor frame on the scene
surfaces, exact constant-velocity poses, determinism in the seed, argument checks. A few short
sequences of 28k-ray scans: the module runs in seconds."""

from __future__ import annotations

import numpy as np
import pytest

from dbenet_core.synthetic import Drive, SyntheticError, generate_degenerate

NOISE = 0.05  # m: 5 x the default range noise (0.01 m)


def world_points(drive: Drive) -> list[np.ndarray]:
    """Every scan's x, y, z mapped into the world frame by its T_world_sensor."""
    return [scan[:, :3] @ T[:3, :3].T + T[:3, 3] for scan, T in zip(drive.scans, drive.poses)]


@pytest.mark.parametrize("kind", ["corridor", "tunnel", "ground"])
def test_scans_are_in_the_sensor_frame_on_the_scene_surfaces(kind):
    drive = generate_degenerate(kind, num_scans=6, speed=8.0)
    assert len(drive.scans) == 6 and drive.poses.shape == (6, 4, 4)
    for scan, world in zip(drive.scans, world_points(drive)):
        assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 10_000
        assert np.all((scan[:, 3] >= 0.0) & (scan[:, 3] <= 1.0))
        assert np.max(drive.mesh.distance_to(world)) < NOISE
    if kind == "tunnel":  # the untransformed scan misses the wall boxes 4 m behind the sensor
        assert np.max(drive.mesh.distance_to(drive.scans[-1][:, :3])) > 0.2


def test_corridor_walls_floor_and_ceiling_even_on_a_curve():
    drive = generate_degenerate("corridor", num_scans=10, yaw_rate_deg=4.0)
    world = np.concatenate(world_points(drive))
    raw = np.concatenate([scan[:, :3] for scan in drive.scans])
    on_floor, on_ceiling = np.abs(world[:, 2] + 1.2) < NOISE, np.abs(world[:, 2] - 1.8) < NOISE
    wall = ~on_floor & ~on_ceiling
    assert wall.mean() > 0.5 and on_floor.mean() > 0.1 and on_ceiling.mean() > 0.02
    assert np.max(np.abs(np.abs(world[wall, 1]) - 2.0)) < NOISE
    assert np.max(np.abs(np.abs(raw[wall, 1]) - 2.0)) > 0.2  # the yawed sensor frame is not the world's


def test_ground_is_one_plane_and_tunnel_has_wall_boxes():
    ground = np.concatenate(world_points(generate_degenerate("ground", num_scans=3, yaw_rate_deg=20.0)))
    assert np.max(np.abs(ground[:, 2] + 1.5)) < NOISE
    tunnel = np.concatenate(world_points(generate_degenerate("tunnel", num_scans=40, seed=1)))
    shell = np.minimum.reduce([np.abs(np.abs(tunnel[:, 1]) - 3.0), np.abs(tunnel[:, 2] + 1.2), np.abs(tunnel[:, 2] - 3.8)])
    boxes = tunnel[shell > 0.1]
    assert len(boxes) > 1000 and np.all((np.abs(boxes[:, 1]) > 2.3) & (np.abs(boxes[:, 1]) < 3.0))
    assert np.any(boxes[:, 1] > 0) and np.any(boxes[:, 1] < 0)  # alternating sides


def test_poses_advance_at_speed_over_rate():
    drive = generate_degenerate("tunnel", num_scans=8, rate_hz=20.0, speed=6.0)
    np.testing.assert_allclose(drive.times, np.arange(8) / 20.0)
    np.testing.assert_allclose(drive.poses[:, :3, :3], np.broadcast_to(np.eye(3), (8, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(drive.poses[:, :3, 3], np.c_[np.arange(8) * 0.3, np.zeros((8, 2))], atol=1e-12)
    curve = generate_degenerate("ground", num_scans=8, rate_hz=20.0, speed=6.0, yaw_rate_deg=10.0).poses
    yaw = np.degrees(np.arctan2(curve[:, 1, 0], curve[:, 0, 0]))
    np.testing.assert_allclose(np.diff(yaw), 0.5, atol=1e-9)
    chord = 2 * (6.0 / np.radians(10.0)) * np.sin(np.radians(0.5) / 2)  # a 0.3 m arc of the circle
    np.testing.assert_allclose(np.linalg.norm(np.diff(curve[:, :3, 3], axis=0), axis=1), chord, atol=1e-12)


def test_same_seed_same_scans_and_lidar_options():
    a, b = (generate_degenerate("tunnel", num_scans=3, seed=7) for _ in range(2))
    assert all(np.array_equal(x, y) for x, y in zip(a.scans, b.scans))
    other = generate_degenerate("tunnel", num_scans=3, seed=8)
    assert not np.array_equal(a.mesh.vertices, other.mesh.vertices)
    coarse = generate_degenerate("corridor", num_scans=1, num_beams=16, azimuth_resolution_deg=1.0, dropout=0.0)
    assert 0.9 * 16 * 360 < len(coarse.scans[0]) <= 16 * 360


@pytest.mark.parametrize("args, message", [
    (dict(kind="cave"), "unknown degenerate kind"),
    (dict(kind="ground", num_scans=0), "num_scans"),
    (dict(kind="ground", rate_hz=0.0), "rate_hz"),
    (dict(kind="ground", speed=-1.0), "speed"),
    (dict(kind="ground", speed="fast"), "speed"),
    (dict(kind="ground", seed=-1), "seed"),
    (dict(kind="ground", beams=16), "unknown option"),
    (dict(kind="corridor", num_scans=40, yaw_rate_deg=10.0), "drifts"),
])
def test_bad_arguments_raise(args, message):
    with pytest.raises(SyntheticError, match=message):
        generate_degenerate(**args)
