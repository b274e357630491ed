"""Tracking (dbenet_core.tracking) and one tracked step (dbenet_core.odometry.track) on their own:
GICP against the local map, each health check (NaN, fitness, RMSE), the degeneracy per direction
and its solution remapping, and the jump gate with its second seed. Scenes are ray-cast
(dbenet_core.synthetic) with exact poses, so each check is tested against a known truth."""

from __future__ import annotations

import numpy as np
import pytest

from dbenet_core.config import OdometryConfig
from dbenet_core.geometry import invert_transform, make_transform, motion_magnitude
from dbenet_core.odometry.track import track_scan
from dbenet_core.synthetic import SpinningLidar, generate_degenerate, generate_drive
from dbenet_core.synthetic.meshes import MeshBuilder, box, height_field, pose
from dbenet_core.synthetic.sensors import Raycaster
from dbenet_core.tracking import Tracker

LIDAR = SpinningLidar(num_beams=32, elevation_max_deg=15.0, elevation_min_deg=-25.0, azimuth_resolution_deg=0.4,
                      max_range=50.0, min_range=0.5, range_noise=0.01, dropout=0.0)
PERIOD_M = 4.0  # the repeating scene's period along x


def offset(x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [x, y, 0.0])


def mapped_tracker(map_scan: np.ndarray, **config) -> Tracker:
    """A tracker whose map is ``map_scan`` ([N, 3], sensor frame) at the identity pose."""
    tracker = Tracker(OdometryConfig(tracking_voxel=0.5, **config), 0.5, 50.0)
    tracker.map.add(np.eye(4), tracker.prepare(map_scan, None, np.eye(4)))
    return tracker


@pytest.fixture(scope="module")
def street():
    """Two scans of a street 1 m apart (sensor frames) and their relative pose T_0_1."""
    drive = generate_drive(2, seed=4, azimuth_resolution_deg=0.4)
    return drive.scans[0][:, :3], drive.scans[1][:, :3], invert_transform(drive.poses[0]) @ drive.poses[1]


@pytest.fixture(scope="module")
def repeating():
    """A ground plane with boxes every PERIOD_M metres on both sides of the x axis: scans at
    x = 0 and x = 0.4 (sensor frames), alike at every period."""
    builder = MeshBuilder()
    builder.add(height_field(np.array([-100.0, 100.0]), np.array([-100.0, 100.0]), np.zeros((2, 2))),
                pose(0.0, (0.0, 0.0, -1.5)), 0.3, (0.5, 0.5, 0.5))
    for x in np.arange(-80.0, 80.0, PERIOD_M):
        for side in (-1.0, 1.0):
            builder.add(box(1.0, 1.0, 2.0), pose(0.3 * side, (x, side * 5.0, -0.5)), 0.8, (0.8, 0.6, 0.2))
    raycaster, rng = Raycaster(builder.build()), np.random.default_rng(0)
    return [LIDAR.scan(raycaster, offset(x), rng)[:, :3] for x in (0.0, 0.4)]


def test_tracking_corrects_a_prior_that_is_off(street):
    first, second, truth = street
    tracker = mapped_tracker(first)
    result = tracker.track(tracker.prepare(second, None, np.eye(4)), truth @ offset(0.4, -0.3, 2.0))
    rotation_deg, translation = motion_magnitude(invert_transform(truth) @ result.pose)
    assert result.reason is None and result.fitness > 0.8
    assert translation < 0.03 and rotation_deg < 0.2, (translation, rotation_deg)
    assert not result.degeneracy.any, result.degeneracy.describe()


def test_a_scan_of_another_place_fails_the_fitness_check(street):
    first, _, _ = street
    other = generate_degenerate("tunnel", 1).scans[0][:, :3]
    tracker = mapped_tracker(first)
    result = tracker.track(tracker.prepare(other, None, np.eye(4)), np.eye(4))
    assert result.reason is not None and result.reason.startswith("tracking fitness"), result.reason


def test_the_rmse_check_refuses_a_fit_looser_than_max_rmse(street):
    first, second, truth = street
    tracker = mapped_tracker(first, max_rmse=0.01)  # the scans' noise alone is 1 cm
    result = tracker.track(tracker.prepare(second, None, np.eye(4)), truth)
    assert result.reason is not None and "inlier RMSE" in result.reason, result.reason


def test_a_non_finite_estimate_fails_the_nan_check(street):
    first, second, _ = street
    tracker = mapped_tracker(first)
    seed = np.eye(4)
    seed[0, 3] = np.nan
    result = tracker.track(tracker.prepare(second, None, np.eye(4)), seed)
    assert result.reason is not None and "NaN" in result.reason, result.reason


def test_in_a_corridor_the_unconstrained_axis_keeps_the_prior_and_the_rest_is_corrected():
    corridor = generate_degenerate("corridor", 2, rate_hz=10.0, speed=5.0)
    truth = invert_transform(corridor.poses[0]) @ corridor.poses[1]
    tracker = mapped_tracker(corridor.scans[0][:, :3])
    prior = truth @ offset(0.8, 0.3, 0.0)  # 0.8 m too far along the corridor, 0.3 m off to the side
    result = tracker.track(tracker.prepare(corridor.scans[1][:, :3], None, np.eye(4)), prior)
    assert result.reason is None, result.reason
    assert len(result.degeneracy.translation) == 1 and abs(result.degeneracy.translation[0][0]) > 0.99
    assert len(result.degeneracy.rotation) == 0, "walls, floor and ceiling constrain every rotation"
    # ICP alone slides 6 cm along the corridor from this prior; the remapped estimate keeps the prior's x
    assert result.pose[0, 3] == pytest.approx(prior[0, 3], abs=1e-3), "x comes from the prior, not from sliding"
    assert abs(result.pose[1, 3] - truth[1, 3]) < 0.03, "y is constrained by the walls and corrected"


def test_on_open_ground_x_y_and_yaw_are_unconstrained():
    ground = generate_degenerate("ground", 2)
    tracker = mapped_tracker(ground.scans[0][:, :3])
    result = tracker.track(tracker.prepare(ground.scans[1][:, :3], None, np.eye(4)), np.eye(4))
    assert len(result.degeneracy.translation) == 2 and len(result.degeneracy.rotation) == 1
    assert abs(result.degeneracy.rotation[0][2]) > 0.99, "yaw"
    assert np.allclose(result.pose[:2, 3], 0.0, atol=1e-6) and abs(result.pose[2, 3]) < 0.02


def test_a_jump_beyond_the_gate_confirmed_from_a_second_seed_stands(street):
    first, second, truth = street
    tracker = mapped_tracker(first, max_correction=0.2)
    prepared = tracker.prepare(second, None, np.eye(4))
    prior = truth @ offset(0.5, 0.0, 0.0)  # the prior 0.5 m off: beyond the 0.2 m gate, within reach
    tracked = track_scan(tracker, prepared, np.eye(4), prior, (0.2, 5.0), (0.3, 1.0), poor_guess=False)
    assert tracked.result.reason is None and "confirmed from rest" in tracked.note
    assert motion_magnitude(invert_transform(truth) @ tracked.result.pose)[1] < 0.03


def test_a_jump_to_an_alias_that_a_second_seed_does_not_confirm_is_refused(repeating):
    here, ahead = repeating  # the truth: ahead is 0.4 m past here
    tracker = mapped_tracker(here)
    prepared = tracker.prepare(ahead, None, np.eye(4))
    last = offset(-0.6)  # the last pose, and a prior that overshoots by 2.8 m towards the next period's alias
    prior = offset(0.4 + 2.8)
    unguarded = tracker.track(prepared, prior)
    alias_error = motion_magnitude(invert_transform(offset(0.4)) @ unguarded.pose)[1]
    assert unguarded.reason is None and alias_error > 3.0, "ICP alone converges to the alias, healthy"
    tracked = track_scan(tracker, prepared, last, prior, (0.5, 5.0), (0.3, 1.0), poor_guess=False)
    assert tracked.result.reason is not None and "not confirmed from a second seed" in tracked.result.reason


def test_a_degeneracy_names_its_directions_with_a_canonical_sign():
    from dbenet_core.degeneracy import Degeneracy

    degeneracy = Degeneracy(np.array([[-1.0, 0.0, 0.0]]), np.array([[0.0, 0.6, -0.8]]), np.eye(3), np.eye(3))
    assert degeneracy.describe() == "translation along (1.00, -0.00, -0.00); rotation along (-0.00, -0.60, 0.80)"
    assert Degeneracy(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(3), np.eye(3)).describe() == "none"


def _tracked_with(degeneracy, local: np.ndarray):
    from dbenet_core.tracking import TrackResult

    return TrackResult(np.eye(4), None, 1.0, 0.01, 100, 100, local, 1.0, np.zeros((0, 3)), 3, degeneracy)


def test_blind_travel_variances_sum_to_sigma_v_t_plus_a_t_squared_over_2_along_the_unconstrained_directions():
    from dbenet_core.degeneracy import Degeneracy
    from dbenet_core.odometry.blind import BlindTravel

    config = OdometryConfig(blind_speed=10.0, blind_turn_rate_deg=90.0, blind_acceleration=1.0,
                            blind_angular_acceleration_deg=10.0)
    local = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
    constrained = _tracked_with(Degeneracy(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(3), np.eye(3)), local)
    along_x = _tracked_with(Degeneracy(np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]),
                                       np.diag([0.0, 1.0, 1.0]), np.diag([1.0, 1.0, 0.0])), local)
    blind = BlindTravel(config)
    covariance, warning = blind.covariance(constrained, 0.1, (0.5, 2.0))
    assert np.array_equal(covariance, local) and warning is None
    steps = [blind.covariance(along_x, 0.1, (0.5, 2.0)) for _ in range(3)]  # motion observed: 0.5 m/s, 2 deg/s
    t = 0.3
    assert sum(c[0, 0] for c, _ in steps) == pytest.approx((0.5 * t + 1.0 * t**2 / 2) ** 2)
    assert sum(c[5, 5] for c, _ in steps) == pytest.approx(np.radians(2.0 * t + 10.0 * t**2 / 2) ** 2)
    assert all(c[1, 1] == local[1, 1] and c[3, 3] == local[3, 3] for c, _ in steps), "constrained axes keep theirs"
    assert "translation along (1.00, 0.00, 0.00)" in steps[-1][1] and "after 0.3 s blind" in steps[-1][1]
    blind.covariance(constrained, 0.1, (0.5, 2.0))  # constrained again: the next blind stretch starts at t = 0
    restarted, _ = blind.covariance(along_x, 0.2, (0.5, 2.0))
    assert restarted[0, 0] == pytest.approx((0.5 * 0.2 + 0.02) ** 2)
    blind.forget()  # a new segment that never observed the motion: the assumed blind speed and turn rate
    unobserved, _ = blind.covariance(along_x, None, (0.5, 2.0))  # no stamps: a scan counts 0.1 s
    assert unobserved[0, 0] == pytest.approx((10.0 * 0.1 + 0.005) ** 2)
    assert unobserved[5, 5] == pytest.approx(np.radians(90.0 * 0.1 + 0.05) ** 2)


def test_the_adaptive_threshold_is_the_rms_of_the_model_deviations_above_min_motion():
    from dbenet_core.tracking import AdaptiveThreshold

    threshold = AdaptiveThreshold(initial=2.0, min_motion=0.1, max_range=50.0)
    assert threshold.sigma == 2.0
    threshold.update(offset(0.05))  # below min_motion: ignored
    assert threshold.sigma == 2.0
    threshold.update(offset(0.3))
    threshold.update(offset(0.0, 0.0, 1.0))  # 1 deg measured as its arc at 50 m
    arc = 2.0 * 50.0 * np.sin(np.radians(1.0) / 2.0)
    assert threshold.sigma == pytest.approx(np.sqrt((0.3**2 + arc**2) / 2.0))


def test_inside_a_sphere_no_rotation_is_constrained_and_tracking_fails():
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(40_000, 3))
    sphere = 10.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)  # every normal through the sensor
    tracker = mapped_tracker(sphere[:20_000])
    result = tracker.track(tracker.prepare(sphere[20_000:], None, np.eye(4)), offset(0.2))
    assert len(result.degeneracy.rotation) == 3 and len(result.degeneracy.translation) == 0
    assert result.reason is not None and "degenerate in every direction" in result.reason, result.reason
