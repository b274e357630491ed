"""Synthetic scenes and sensors (dbenet_core.synthetic): exact ground truth, determinism, layouts,
the real sensors' beam layouts, Kinect noise, TSDF fragments, sites, rooms, parallel sets.

Sizes are small (coarse LiDAR columns, strided depth pixels, few frames) so the module runs in seconds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dbenet_core.datasets.kitti import KittiSequence
from dbenet_core.datasets.threedmatch import ThreeDMatchTest, read_gt_info
from dbenet_core.datasets.training_pairs import kitti_records, threedmatch_records
from dbenet_core.geometry import invert_transform, make_transform, transform_points
from dbenet_core.io import read_points
from dbenet_core.synthetic import (
    DepthCamera,
    SyntheticError,
    fragment_pairs,
    generate_drive,
    generate_indoor_fragments,
    generate_indoor_scene,
    overlap_ratio,
    write_kitti_sequence,
    write_threedmatch_test,
    write_threedmatch_train,
)
from dbenet_core.synthetic import cli
from dbenet_core.synthetic.fragments import aim_at_furniture, camera_path, voxel_average
from dbenet_core.synthetic.kinect import KinectNoise, kinect_depth, render_depth
from dbenet_core.synthetic.lidar_models import lidar_model
from dbenet_core.synthetic.meshes import MeshBuilder, box, pose
from dbenet_core.synthetic.parallel import synthesize_indoor, synthesize_lidar
from dbenet_core.synthetic.room import ROOM_SIZES, room_scene
from dbenet_core.synthetic.sensors import Raycaster
from dbenet_core.synthetic.site import resample_path, site_cells
from dbenet_core.synthetic.tsdf import THREEDMATCH_VOLUME, TsdfOptions, tsdf_fragment
from dbenet_core.synthetic.walk import generate_site_walk
from dbenet_core.synthetic.writers import information_matrix

DRIVE_OPTIONS = {"azimuth_resolution_deg": 0.72}  # 500 columns x 64 beams
INDOOR_OPTIONS = {"frames_per_fragment": 3, "stride": 8, "yaw_per_fragment_deg": 30.0}  # 80 x 60 rays per frame
RANGE_NOISE = 0.02  # the LiDAR's default range noise (m)


@pytest.fixture(scope="module")
def drive():
    return generate_drive(3, seed=1, **DRIVE_OPTIONS)


@pytest.fixture(scope="module")
def room():
    return generate_indoor_scene("synth-test-room", 5, seed=0, **INDOOR_OPTIONS)


def world_distances(mesh, points: np.ndarray, T_world_sensor: np.ndarray) -> np.ndarray:
    return mesh.distance_to(transform_points(points[:, :3], T_world_sensor))


def test_scans_overlay_the_street_mesh_within_the_range_noise(drive) -> None:
    for scan, T_world_sensor in zip(drive.scans, drive.poses):
        distances = world_distances(drive.mesh, scan, T_world_sensor)
        assert np.median(distances) < RANGE_NOISE
        assert np.percentile(distances, 99) < 4 * RANGE_NOISE
    shifted = drive.poses[0] @ make_transform(np.eye(3), [0.0, 0.0, 0.15])
    assert np.median(world_distances(drive.mesh, drive.scans[0], shifted)) > 2 * RANGE_NOISE


def test_drive_is_a_smooth_ten_hertz_trajectory_with_kitti_like_scans(drive) -> None:
    np.testing.assert_allclose(np.diff(drive.times), 0.1)
    steps = np.linalg.norm(np.diff(drive.poses[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.85) & (steps < 1.15))  # about 10 m/s
    turn = [np.degrees(Rotation.from_matrix(invert_transform(a)[:3, :3] @ b[:3, :3]).magnitude())
            for a, b in zip(drive.poses[:-1], drive.poses[1:])]
    assert max(turn) < 3.0
    for scan in drive.scans:
        assert scan.dtype == np.float32 and scan.shape[1] == 4
        assert len(scan) > 0.5 * 64 * 500
        assert scan[:, 3].min() >= 0.0 and scan[:, 3].max() <= 1.0 and np.ptp(scan[:, 3]) > 0.3
        elevation = np.degrees(np.arctan2(scan[:, 2], np.linalg.norm(scan[:, :2], axis=1)))
        assert elevation.min() > -25.5 and elevation.max() < 2.5
        assert np.linalg.norm(scan[:, :3], axis=1).max() <= 100.0 + 5 * RANGE_NOISE


def test_drive_is_deterministic_in_its_seed(drive) -> None:
    again = generate_drive(3, seed=1, **DRIVE_OPTIONS)
    np.testing.assert_array_equal(again.poses, drive.poses)
    for a, b in zip(again.scans, drive.scans):
        np.testing.assert_array_equal(a, b)
    other = generate_drive(3, seed=2, **DRIVE_OPTIONS)
    assert not np.allclose(other.poses[-1], drive.poses[-1])
    assert len(other.mesh.triangles) != len(drive.mesh.triangles)


def test_kitti_sequence_reads_back_with_the_relative_poses(drive, tmp_path: Path) -> None:
    write_kitti_sequence(drive, tmp_path, "07")
    sequence = KittiSequence.load(tmp_path, "07")
    assert len(sequence) == len(drive.scans)
    for index, scan in enumerate(drive.scans):
        np.testing.assert_array_equal(sequence.scan(index), scan)
    np.testing.assert_allclose(sequence.times, drive.times)
    expected = invert_transform(drive.poses[0]) @ drive.poses
    np.testing.assert_allclose(sequence.poses_velo, expected, atol=1e-9)
    # The stored poses are KITTI camera-0 poses, not the velodyne poses themselves.
    assert not np.allclose(sequence.poses_camera, expected)


def test_fragments_overlay_the_room_mesh_within_the_depth_noise(room) -> None:
    camera = DepthCamera()
    for fragment in room.fragments:
        distances = world_distances(room.mesh, fragment.points, fragment.pose)
        assert np.median(distances) < camera.depth_sigma(2.0)
        assert np.percentile(distances, 99) < 3 * camera.depth_sigma(camera.max_depth)
        assert np.linalg.norm(fragment.points, axis=1).max() < 2.0 * camera.max_depth
    tilted = room.fragments[0].pose @ make_transform(Rotation.from_euler("y", 3, degrees=True).as_matrix(), [0, 0, 0])
    assert np.median(world_distances(room.mesh, room.fragments[0].points, tilted)) > 3 * camera.depth_sigma(2.0)


def test_depth_noise_grows_with_range(room) -> None:
    camera = DepthCamera(stride=4, dropout=0.0)
    raycaster = Raycaster(room.mesh)
    frames = [(camera.capture(raycaster, f.pose, np.random.default_rng(0)), f.pose) for f in room.fragments]
    (points, colors), T = max(frames, key=lambda frame: min(np.sum(frame[0][0][:, 2] < 1.8), np.sum(frame[0][0][:, 2] > 2.6)))
    assert len(points) == len(colors) > 0.5 * 160 * 120
    distances = world_distances(room.mesh, points, T)
    near, far = distances[points[:, 2] < 1.8], distances[points[:, 2] > 2.6]
    assert len(near) > 100 and len(far) > 100
    assert np.median(far) > 2 * np.median(near)
    assert points[:, 2].min() >= camera.min_depth - 0.05 and points[:, 2].max() <= camera.max_depth + 0.15


def test_indoor_fragments_are_deterministic_in_their_seed() -> None:
    first = generate_indoor_fragments(1, 2, seed=5, **INDOOR_OPTIONS)
    again = generate_indoor_fragments(1, 2, seed=5, **INDOOR_OPTIONS)
    other = generate_indoor_fragments(1, 2, seed=6, **INDOOR_OPTIONS)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.pose, b.pose)
    assert not np.allclose(first[0].pose, other[0].pose)
    assert first[0].scene != other[0].scene


def test_overlap_ratio_counts_points_within_the_radius() -> None:
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0.0]), -1).reshape(-1, 3) * 0.1
    shift = make_transform(np.eye(3), [0.5, 0.0, 0.0])  # half of b's columns land on a
    assert overlap_ratio(grid, grid, np.eye(4), 0.01) == 1.0
    assert overlap_ratio(grid, grid, shift, 0.01) == pytest.approx(0.5)
    with pytest.raises(SyntheticError, match=r"\[N, 3\]"):
        overlap_ratio(grid[:, :2], grid, np.eye(4), 0.01)


def full_overlap(points_i: np.ndarray, points_j: np.ndarray, T_i_j: np.ndarray, radius: float) -> float:
    distances, _ = cKDTree(points_i).query(transform_points(points_j, T_i_j), distance_upper_bound=radius)
    return float(np.mean(np.isfinite(distances)))


@pytest.mark.parametrize("benchmark, low, high", [("3DMatch", 0.30, 1.0), ("3DLoMatch", 0.10, 0.30)])
def test_threedmatch_test_layout_reads_back_with_pairs_in_the_overlap_range(room, tmp_path, benchmark, low, high):
    written = write_threedmatch_test(room.fragments, tmp_path, benchmark)
    assert written
    test_set = ThreeDMatchTest(tmp_path, benchmark)
    assert test_set.scenes == [room.name]
    poses = {fragment.index: fragment.pose for fragment in room.fragments}
    for pair in test_set.pairs(room.name):
        assert pair.num_fragments == len(room.fragments)
        np.testing.assert_allclose(pair.transformation, invert_transform(poses[pair.i]) @ poses[pair.j], atol=1e-6)
        points_i = test_set.fragment(room.name, pair.i)
        points_j = read_points(tmp_path / "fragments" / room.name / f"cloud_bin_{pair.j}.ply")
        assert low - 0.05 < full_overlap(points_i, points_j, pair.transformation, 0.0375) <= high + 0.05
        info = pair.information
        np.testing.assert_allclose(info, info.T)
        np.testing.assert_allclose(np.diag(info)[:3], info[0, 0])


def test_gt_info_gives_the_mean_squared_displacement_of_the_overlap(room, tmp_path) -> None:
    pair = write_threedmatch_test(room.fragments, tmp_path, "3DMatch")[0]
    fragments = {fragment.index: fragment for fragment in room.fragments}
    points_i = voxel_average(fragments[pair.i].points, 0.025)[0].astype(np.float64)
    points_j = transform_points(voxel_average(fragments[pair.j].points, 0.025)[0].astype(np.float64), pair.transformation)
    distances, _ = cKDTree(points_j).query(points_i, distance_upper_bound=0.0375)
    overlapping = points_i[np.isfinite(distances)]
    assert pair.information[0, 0] == len(overlapping)
    t, w = np.array([0.03, -0.02, 0.01]), np.radians([0.8, -0.5, 0.3])
    displacement = t + np.cross(w, overlapping)
    error = np.concatenate([t, w])
    predicted = error @ pair.information @ error / pair.information[0, 0]
    assert predicted == pytest.approx(np.mean(np.sum(displacement**2, axis=1)), rel=1e-6)


def test_information_matrix_matches_the_official_3dmatch_gt_info(shared_data) -> None:
    folder = shared_data / "3dmatch" / "redkitchen_0_5"
    official = read_gt_info(shared_data / "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen/gt.info")[(0, 5)]
    ours = information_matrix(np.load(folder / "cloud_bin_0.npy"), np.load(folder / "cloud_bin_5.npy"),
                              np.loadtxt(folder / "gt_T_5_to_0.txt"), 0.0375)
    # The official matrix comes from the raw fragments; ours from the 2.5 cm copies: same structure and signs.
    np.testing.assert_allclose(ours / ours[0, 0], official / official[0, 0], rtol=0.2, atol=0.05)


def test_threedmatch_train_layout_feeds_the_training_pair_reader(room, tmp_path) -> None:
    pairs = write_threedmatch_train(room.fragments, tmp_path)
    assert any(p.overlap >= 0.30 for p in pairs) and any(p.overlap < 0.30 for p in pairs)
    for fragment in room.fragments:
        stored = np.load(tmp_path / f"{room.name}@seq-01_{fragment.index:03d}.npz")
        np.testing.assert_allclose(stored["pcd"], transform_points(fragment.points, fragment.pose), atol=1e-5)
        assert stored["color"].shape == stored["pcd"].shape
    lists = {thr: (tmp_path / f"{room.name}-{thr}.txt").read_text().splitlines() for thr in ("0.30", "0.10")}
    assert set(lists["0.30"]) < set(lists["0.10"])
    for threshold, lines in lists.items():
        assert all(float(line.split()[2]) >= float(threshold) for line in lines)
    assert len(threedmatch_records(tmp_path, 0.30)) == len(lists["0.30"])


def test_generators_reject_bad_input_with_a_clear_error(room, tmp_path) -> None:
    with pytest.raises(SyntheticError, match="num_scans"):
        generate_drive(0)
    with pytest.raises(SyntheticError, match="wheels"):
        generate_drive(2, wheels=4)
    with pytest.raises(SyntheticError, match="seed"):
        generate_indoor_fragments(1, 2, seed=-1)
    with pytest.raises(SyntheticError, match="benchmark"):
        write_threedmatch_test(room.fragments, tmp_path, "3DFoo")
    with pytest.raises(SyntheticError, match="no fragments"):
        write_threedmatch_train([], tmp_path)
    assert fragment_pairs(room.fragments[:1]) == []


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return cli.main(parser.parse_args(argv))


def test_cli_writes_a_kitti_sequence_resumes_and_reports_bad_input(drive, tmp_path, capsys) -> None:
    preview = tmp_path / "scan.png"
    outdoor = ["outdoor", "--out", str(tmp_path), "--scans", "2", "--azimuth-resolution", "1.0", "--preview", str(preview)]
    assert run_cli(outdoor) == 0
    assert len(KittiSequence.load(tmp_path, "00")) == 2
    assert preview.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    written = (tmp_path / "sequences/00/velodyne/000001.bin").stat().st_mtime_ns
    assert run_cli(outdoor) == 0  # the same command again: the finished sequence is kept, not rewritten
    assert (tmp_path / "sequences/00/velodyne/000001.bin").stat().st_mtime_ns == written
    assert run_cli(["outdoor", "--out", str(tmp_path), "--scans", "2"]) == 2
    assert "other settings" in capsys.readouterr().err
    write_kitti_sequence(drive, tmp_path / "other", "00")
    assert run_cli(["outdoor", "--out", str(tmp_path / "other"), "--scans", "2"]) == 2
    assert "already holds scans" in capsys.readouterr().err
    indoor = tmp_path / "indoor"
    assert run_cli(["indoor", "--out", str(indoor), "--fragments", "3", "--frames", "2", "--stride", "8",
                    "--fusion", "voxel"]) == 0
    assert len(list(indoor.glob("synth-s0-room00@seq-01_*.npz"))) == 3
    assert threedmatch_records(indoor, 0.30)
    assert run_cli(["indoor", "--out", str(indoor), "--fragments", "0"]) == 2
    assert "fragments must be an integer >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("name, beams, top, bottom, step", [
    ("hdl64", 64, 2.0, -24.83, None), ("hdl32", 32, 10.67, -30.67, 1.333), ("vlp16", 16, 15.0, -15.0, 2.0),
    ("vlp32", 32, 15.0, -25.0, None), ("os0-64", 64, 45.5, -44.7, 90.2 / 63)])
def test_lidar_models_scan_with_their_real_beam_layouts_and_ranges(name, beams, top, bottom, step) -> None:
    lidar = lidar_model(name, azimuth_resolution_deg=3.0)
    elevations = lidar.elevations()
    assert lidar.num_beams == len(elevations) == beams
    assert elevations.max() == pytest.approx(top, abs=0.01) and elevations.min() == pytest.approx(bottom, abs=0.01)
    if step is not None:
        np.testing.assert_allclose(np.diff(elevations), -step, atol=0.002)
    if name == "hdl64":  # two blocks of 32 lasers: the upper 1/3 deg apart, the lower about 1/2 deg
        np.testing.assert_allclose(np.diff(elevations[:32]), -1 / 3, atol=0.002)
        np.testing.assert_allclose(np.diff(elevations[32:]), -0.516, atol=0.002)
    rng = np.random.default_rng(0)
    for half_size in (20.0, 1.4):  # the sensor in the middle of a closed box: far and too-near walls
        builder = MeshBuilder()
        builder.add(box(2 * half_size, 2 * half_size, 2 * half_size), np.eye(4), 0.5, (0.5, 0.5, 0.5))
        scan = lidar.scan(Raycaster(builder.build()), np.eye(4), rng)
        ranges = np.linalg.norm(scan[:, :3], axis=1)
        assert ranges.min() >= lidar.min_range - 4 * lidar.range_noise
        assert ranges.max() <= lidar.max_range + 4 * lidar.range_noise
        if half_size > 10.0:  # every return lies on one of the beams, and every beam returns
            measured = np.degrees(np.arcsin(scan[:, 2] / ranges))
            nearest = np.abs(measured[:, None] - elevations[None, :])
            assert nearest.min(axis=1).max() < 0.01
            assert len(np.unique(nearest.argmin(axis=1))) == beams
            assert 0.3 < len(scan) / (beams * 120) < 1.0  # dropouts and range loss (20-35 m here)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != "synth.json"}


def test_parallel_sets_are_deterministic_whatever_the_worker_count(tmp_path) -> None:
    lidar = {"sequences": 2, "scans": 2, "site": "mixed", "sensor": "mixed", "azimuth_resolution_deg": 4.0}
    indoor = {"scenes": 2, "fragments": 2, "fusion": "tsdf", "frames_per_fragment": 3, "stride": 8}
    for name, synthesize, options in (("lidar", synthesize_lidar, lidar), ("indoor", synthesize_indoor, indoor)):
        one = synthesize(tmp_path / f"{name}1", seed=3, workers=1, **options)
        two = synthesize(tmp_path / f"{name}2", seed=3, workers=2, **options)
        assert [s.name for s in one] == [s.name for s in two] and len(one) == 2
        assert _files(tmp_path / f"{name}1") == _files(tmp_path / f"{name}2") != {}
        again = synthesize(tmp_path / f"{name}2", seed=3, workers=1, **options)
        assert [s.seconds for s in again] == [0.0, 0.0]  # finished items are kept
    assert len(kitti_records(tmp_path / "lidar1", min_distance=0.5)) == 2  # the training reader pairs the scans
    other = synthesize_lidar(tmp_path / "other", seed=4, workers=1, **lidar)
    assert _files(tmp_path / "other") != _files(tmp_path / "lidar1") and other[0].settings["seed"] == 4


def test_tsdf_fragments_are_closed_surfaces_at_the_voxel_spacing() -> None:
    rng = np.random.default_rng(3)
    mesh, room = room_scene(rng)
    camera = DepthCamera(stride=4)
    poses = camera_path(room, 6, np.radians(1.0), rng, shake=0.003)
    options = TsdfOptions()
    points, colors = tsdf_fragment(camera, KinectNoise(), Raycaster(mesh), poses, options, rng)
    assert len(points) > 5000 and colors.min() >= 0.0 and colors.max() <= 1.0
    low, high = np.array(THREEDMATCH_VOLUME).T
    assert np.all((points >= low) & (points <= high))
    distances = world_distances(mesh, points, poses[0])
    assert np.median(distances) < 0.01 and np.percentile(distances, 95) < 0.03
    spacing = cKDTree(points).query(points, k=2)[0][:, 1]
    # zero crossings of the TSDF along the grid axes: every point has a neighbour within one voxel
    assert 0.2 * options.voxel_length < np.median(spacing) < 0.8 * options.voxel_length
    assert np.percentile(spacing, 99) < 1.1 * options.voxel_length
    cells = np.floor(voxel_average(points, 0.025)[0] / 0.025).astype(np.int64)
    occupied = {tuple(cell) for cell in cells}
    offsets = [np.array(o) for o in np.ndindex(3, 3, 3) if o != (1, 1, 1)]
    neighbours = np.array([sum(tuple(cell + o - 1) in occupied for o in offsets) for cell in cells])
    assert np.mean(neighbours >= 3) > 0.95  # surfaces, not scattered points


def test_tsdf_fragment_points_take_the_colour_of_the_surface_they_lie_on() -> None:
    T_world_camera = pose(0.8, (1.0, -2.0, 0.3))  # not the identity: the colours are looked up in the world
    builder = MeshBuilder()
    builder.add(box(8.0, 8.0, 0.02), T_world_camera @ pose(0.0, (0.0, 0.0, 2.5)), 0.5, (0.9, 0.1, 0.1))  # a red wall 2.5 m ahead
    builder.add(box(0.4, 0.4, 0.4), T_world_camera @ pose(0.0, (0.0, 0.0, 1.2)), 0.5, (0.1, 0.1, 0.9))  # a blue box, front at 1.0 m
    points, colors = tsdf_fragment(DepthCamera(stride=4), KinectNoise(), Raycaster(builder.build()),
                                   np.tile(T_world_camera, (4, 1, 1)), TsdfOptions(), np.random.default_rng(0))
    box_front, wall = points[:, 2] < 1.1, points[:, 2] > 2.4
    assert box_front.sum() > 100 and wall.sum() > 1000
    np.testing.assert_allclose(colors[box_front], np.tile([0.1, 0.1, 0.9], (box_front.sum(), 1)), atol=1e-6)
    np.testing.assert_allclose(colors[wall], np.tile([0.9, 0.1, 0.1], (wall.sum(), 1)), atol=1e-6)


def test_kinect_depth_is_quantised_in_disparity_and_shadowed_left_of_edges() -> None:
    builder = MeshBuilder()
    builder.add(box(8.0, 8.0, 0.02), pose(0.0, (0.0, 0.0, 2.5)), 0.5, (0.7, 0.7, 0.7))  # a wall 2.5 m ahead
    builder.add(box(0.4, 0.4, 0.4), pose(0.0, (0.0, 0.0, 1.2)), 0.5, (0.7, 0.7, 0.7))  # a box, front face at 1.0 m
    camera, noise = DepthCamera(stride=2), KinectNoise(blob_fraction=0.0, pixel_dropout=0.0)
    render = render_depth(camera, Raycaster(builder.build()), np.eye(4))
    depth = kinect_depth(render, camera, noise, np.random.default_rng(0))
    fb = camera.fx * noise.baseline
    wall = depth[(render.depth > 2.4) & (depth > 0)]
    steps = fb / wall / noise.disparity_step
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-3)
    assert 0.0 < np.std(wall) < 0.03 and abs(np.median(wall) - 2.49) < 0.02
    row = depth.shape[0] // 2
    box_columns = np.flatnonzero(render.depth[row] < 1.5)
    shadow_px = int(fb * (1 / 1.0 - 1 / 2.49) / camera.stride)  # 11 columns of the 320-column image
    left = depth[row - 5:row + 5, box_columns[0] - shadow_px + 1:box_columns[0] - 1]
    right = depth[row - 5:row + 5, box_columns[-1] + 3:box_columns[-1] + shadow_px]
    assert np.mean(left == 0) > 0.9 and np.mean(right == 0) < 0.1


def test_site_walks_are_handheld_paths_through_closed_sites() -> None:
    walk = generate_site_walk(4, seed=2, azimuth_resolution_deg=2.0)
    steps = np.linalg.norm(np.diff(walk.poses[:, :2, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.25, atol=0.15)
    assert np.all((walk.poses[:, 2, 3] > 1.3) & (walk.poses[:, 2, 3] < 1.9))
    tilt = np.degrees(np.arccos(walk.poses[:, 2, 2]))
    assert np.all(tilt < 20.0)
    for scan, T in zip(walk.scans, walk.poses):
        assert np.median(world_distances(walk.mesh, scan, T)) < 0.02
    for seed in range(8):
        cells, waypoints = site_cells(np.random.default_rng(seed), 80.0)
        assert not any(a.overlaps(b, margin=0.0) for i, a in enumerate(cells) for b in cells[i + 1:])
        path = resample_path(waypoints, 0.5)
        inside = [any(np.all(p >= c.low) and np.all(p <= c.high) for c in cells) for p in path]
        assert all(inside) and {c.kind for c in cells} == {"hall", "corridor"}


@pytest.mark.parametrize("kind", sorted(ROOM_SIZES))
def test_rooms_have_real_proportions_and_furniture_off_the_camera_disk(kind) -> None:
    for seed in range(3):
        mesh, room = room_scene(np.random.default_rng(seed), kind)
        (x_range, y_range, h_range) = ROOM_SIZES[kind]
        assert x_range[0] <= room.size_x <= x_range[1] and y_range[0] <= room.size_y <= y_range[1]
        assert h_range[0] <= room.height <= h_range[1]
        assert len(mesh.triangles) > 2000 and len(room.occupied) >= 3
        assert all(f.distance_to(room.free_centre) >= room.free_radius for f in room.occupied)
        assert not any(a.intersects(b) for i, a in enumerate(room.occupied) for b in room.occupied[i + 1:])


def test_the_camera_turns_and_looks_down_toward_furniture_in_view() -> None:
    yaw, positions, height = np.zeros(60), np.zeros((60, 2)), np.full(60, 1.5)
    target = np.array([[2.0 * np.cos(0.4), 2.0 * np.sin(0.4)]])  # 2 m away, 23 deg to the left
    aimed_yaw, pitch = aim_at_furniture(yaw, positions, height, target)
    assert np.all((aimed_yaw > 0.1) & (aimed_yaw <= 0.4 + 1e-9))
    np.testing.assert_allclose(pitch, -np.arctan2(1.5 - 0.6, 2.0), atol=0.05)
    behind = aim_at_furniture(yaw, positions, height, -target)  # out of view: the steady turn is kept
    np.testing.assert_allclose(behind[0], yaw, atol=1e-6)


def test_the_kitti_car_hides_the_ground_around_the_hdl64_as_in_kitti() -> None:
    builder = MeshBuilder()
    builder.add(box(200.0, 200.0, 0.1), pose(0.0, (0.0, 0.0, -1.73 - 0.05)), 0.5, (0.5, 0.5, 0.5))  # the road
    scan = lidar_model("hdl64", azimuth_resolution_deg=1.0).scan(Raycaster(builder.build()), np.eye(4),
                                                                 np.random.default_rng(0))
    ahead = scan[(np.abs(scan[:, 1]) < 1.0) & (scan[:, 0] > 0.0)]
    aside = scan[np.abs(scan[:, 0]) < 1.0]
    # the real KITTI scan 00/000000's nearest ground returns: 4.56 m ahead, 3.78 m aside
    assert 4.3 < ahead[:, 0].min() < 4.8 and 3.5 < np.abs(aside[:, 1]).min() < 3.9
    unblocked = lidar_model("hdl64", azimuth_resolution_deg=1.0, ego_box=None)
    free = unblocked.scan(Raycaster(builder.build()), np.eye(4), np.random.default_rng(0))
    assert np.abs(free[np.abs(free[:, 1]) < 1.0, 0]).min() < 4.0  # without the car the lowest beam lands at 3.7 m
