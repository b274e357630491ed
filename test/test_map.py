"""``dbenet map`` and the prior-map library: the voxel map from a pose file, a pose topic and the
odometry, map.pcd in float64, the trajectory and the PNG, bounded growth on revisits, the submap
description cache, and bad input. Real rosbag2 bags written with rosbags; FPFH only (no network)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from bag_helpers import write_clouds_bag
from dbenet_core.cli import main as dbenet
from dbenet_core.datasets.kitti import write_poses
from dbenet_core.geometry import invert_transform
from dbenet_core.io import read_points
from dbenet_core.localization import (MapError, PriorMap, SubmapLayout, build_map, describe_submaps, read_map,
                                      write_map)
from dbenet_core.localization import voxel_grid
from dbenet_core.localization.submap_cache import CACHE_NPZ, cache_key
from dbenet_core.localization.voxel_grid import VoxelGrid
from dbenet_core.presets import preset, with_voxel_size
from dbenet_core.synthetic import generate_drive
from dbenet_core.trajectory import Trajectory, read_trajectory, write_tum

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # what dbenet map sets (--threads 1), restored after

SCANS = 6
VOXEL = 0.2
OFFSET = np.array([5e5, 5e6, 100.0])  # a UTM-sized map frame
LAYOUT = SubmapLayout(spacing=1.5, radius=20.0)  # 3 submaps along the 4 m drive


def fpfh_outdoor():
    """The outdoor preset with FPFH (no network weights, fast and deterministic)."""
    config = preset("outdoor")
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"))


@pytest.fixture(scope="module")
def drive():
    """A 6-scan synthetic street drive, 1 m a scan, at a quarter of the HDL-64's columns."""
    return generate_drive(num_scans=SCANS, seed=5, azimuth_resolution_deg=0.72)


@pytest.fixture(scope="module")
def stamps(drive) -> list[int]:
    return [10**9 + round(float(t) * 1e9) for t in drive.times]


@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory, drive, stamps) -> Path:
    """The drive as a bag: clouds on /points, the ground truth on /truth (PoseStamped, frame world)."""
    bag = tmp_path_factory.mktemp("drive") / "bag"
    write_clouds_bag(bag, drive.scans, stamps, poses=("/truth", drive.poses))
    return bag


@pytest.fixture(scope="module")
def tum_poses(tmp_path_factory, drive, stamps) -> Path:
    path = tmp_path_factory.mktemp("poses") / "poses_tum.txt"
    write_tum(path, Trajectory(stamps, drive.poses))
    return path


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory, drive_bag, tum_poses) -> Path:
    """The drive's map folder, built from the TUM file through the command line."""
    out = tmp_path_factory.mktemp("map") / "map"
    assert dbenet(["map", str(drive_bag), "--out", str(out), "--poses", str(tum_poses), "--voxel", str(VOXEL),
                   "--descriptor", "fpfh", "--no-progress"]) == 0
    return out


def voxel_means(scans: list[np.ndarray], poses: np.ndarray, voxel: float, min_range: float, max_range: float
                ) -> np.ndarray:
    """The voxel map computed the plain way (every point kept), rows sorted: the reference."""
    origin = poses[0][:3, 3]
    local = []
    for scan, pose in zip(scans, poses):
        distance = np.linalg.norm(scan[:, :3], axis=1)
        kept = scan[(distance >= min_range) & (distance <= max_range), :3].astype(np.float64)
        local.append(kept @ pose[:3, :3].T + (pose[:3, 3] - origin))
    local = np.concatenate(local)
    _, inverse = np.unique(np.floor(local / voxel).astype(np.int64), axis=0, return_inverse=True)
    sums = np.zeros((inverse.max() + 1, 3))
    np.add.at(sums, inverse.ravel(), local)
    return sort_rows(origin + sums / np.bincount(inverse.ravel())[:, None])


def sort_rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def test_map_from_a_pose_file_writes_the_voxel_map_trajectory_metadata_and_png(map_dir, drive, stamps) -> None:
    config = fpfh_outdoor()
    expected = voxel_means(drive.scans, drive.poses, VOXEL, config.voxel.min_range, config.voxel.max_range)
    prior_map = read_map(map_dir)
    assert prior_map.points.dtype == np.float64 and prior_map.frame == "map" and prior_map.voxel == VOXEL
    np.testing.assert_allclose(sort_rows(prior_map.points), expected, atol=1e-6)  # the TUM file's 9 decimals
    assert len(prior_map.points) < 0.5 * sum(len(scan) for scan in drive.scans)
    trajectory = read_trajectory(map_dir / "trajectory_tum.txt")
    assert trajectory.stamps_ns.tolist() == stamps
    np.testing.assert_allclose(trajectory.poses, drive.poses, atol=1e-8)
    assert prior_map.trajectory is not None and len(prior_map.trajectory) == SCANS
    metadata = json.loads((map_dir / "map.json").read_text())
    assert metadata["scans_used"] == metadata["clouds_read"] == SCANS and metadata["points"] == len(expected)
    assert metadata["pose_source"] == "TUM file poses_tum.txt" and metadata["topic"] == "/points"
    assert (map_dir / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (map_dir / "map.pcd").read_bytes()[:200].decode("ascii", "replace")
    assert "SIZE 8 8 8" in header and "TYPE F F F" in header and "DATA binary" in header


def test_a_map_in_utm_coordinates_keeps_sub_millimetre_precision(tmp_path, drive_bag, drive, stamps) -> None:
    shifted = drive.poses.copy()
    shifted[:, :3, 3] += OFFSET
    config = fpfh_outdoor()
    base = build_map(drive_bag, config, poses=Trajectory(stamps, drive.poses), voxel=VOXEL)
    utm = build_map(drive_bag, config, poses=Trajectory(stamps, shifted), voxel=VOXEL)
    write_map(tmp_path / "utm", utm)
    read_back = read_map(tmp_path / "utm").points
    assert np.array_equal(read_back, utm.points)  # float64 on disk, bit for bit
    assert np.abs(read_back - OFFSET - base.points).max() < 1e-6
    assert np.abs(read_back.astype(np.float32) - read_back).max() > 0.1  # what float32 would have lost


def test_map_from_a_pose_topic_is_in_the_topics_frame(tmp_path, drive_bag, map_dir) -> None:
    build = build_map(drive_bag, fpfh_outdoor(), pose_topic="/truth", voxel=VOXEL)
    assert build.frame == "world" and build.pose_source == "bag topic /truth"
    np.testing.assert_allclose(sort_rows(build.points), sort_rows(read_map(map_dir).points), atol=1e-6)


def test_map_from_a_kitti_file_takes_one_pose_per_cloud(tmp_path, drive_bag, drive, map_dir) -> None:
    write_poses(tmp_path / "poses.txt", drive.poses)
    out = tmp_path / "map"
    assert dbenet(["map", str(drive_bag), "--out", str(out), "--poses", str(tmp_path / "poses.txt"),
                   "--voxel", str(VOXEL), "--no-progress"]) == 0
    np.testing.assert_allclose(sort_rows(read_map(out).points), sort_rows(read_map(map_dir).points), atol=1e-6)


def test_map_from_the_odometry_follows_the_drive(tmp_path, drive_bag, drive, capsys) -> None:
    out = tmp_path / "map"
    assert dbenet(["map", str(drive_bag), "--out", str(out), "--descriptor", "fpfh", "--voxel", str(VOXEL),
                   "--no-progress"]) == 0
    assert "poses: dbenet odometry (fpfh" in capsys.readouterr().out
    trajectory = read_trajectory(out / "trajectory_tum.txt")
    truth = invert_transform(drive.poses[0]) @ drive.poses  # the odometry's frame: the first scan's
    assert len(trajectory) == SCANS and np.allclose(trajectory.poses[0], np.eye(4))
    assert np.linalg.norm(trajectory.poses[:, :3, 3] - truth[:, :3, 3], axis=1).max() < 0.2
    prior_map = read_map(out)
    assert prior_map.frame == "map"
    reference = read_points(out / "map.pcd")
    assert len(reference) == len(prior_map.points) and prior_map.points.dtype == np.float64


def test_revisiting_the_same_place_does_not_grow_the_map(tmp_path, drive) -> None:
    passes, period = 5, 100_000_000
    scans, poses = drive.scans[:3] * passes, np.concatenate([drive.poses[:3]] * passes)
    looped = [10**9 + index * period for index in range(len(scans))]
    write_clouds_bag(tmp_path / "once", scans[:3], looped[:3])
    write_clouds_bag(tmp_path / "loop", scans, looped)
    once = build_map(tmp_path / "once", fpfh_outdoor(), poses=Trajectory(looped[:3], poses[:3]), voxel=VOXEL)
    looping = build_map(tmp_path / "loop", fpfh_outdoor(), poses=Trajectory(looped, poses), voxel=VOXEL)
    assert len(looping.trajectory) == 3 * passes and looping.points_read == passes * once.points_read
    assert len(looping.points) == len(once.points)
    np.testing.assert_allclose(looping.points, once.points, atol=1e-9)


def test_a_malformed_cloud_is_left_out_and_said(tmp_path, drive, stamps, tum_poses, capsys) -> None:
    write_clouds_bag(tmp_path / "bag", drive.scans, stamps, malformed={2})
    assert dbenet(["map", str(tmp_path / "bag"), "--out", str(tmp_path / "map"), "--poses", str(tum_poses),
                   "--no-progress"]) == 0
    assert "warning: 1 of 6 clouds left out" in capsys.readouterr().err
    metadata = json.loads((tmp_path / "map" / "map.json").read_text())
    assert metadata["scans_used"] == 5 and metadata["left_out"][0].startswith("cloud 2: ")


def test_the_voxel_grid_merges_in_batches_to_the_plain_means(monkeypatch) -> None:
    monkeypatch.setattr(voxel_grid, "MIN_MERGE_VOXELS", 50)
    rng = np.random.default_rng(0)
    batches = [rng.uniform(-2, 2, (400, 3)) for _ in range(6)]
    grid = VoxelGrid(0.5, np.zeros(3))
    for batch in batches:
        grid.add(batch)
    assert grid._pending_voxels < max(len(grid._keys), 50)  # merged along the way, not only at the end
    points = np.concatenate(batches)
    _, inverse, counts = np.unique(np.floor(points / 0.5).astype(int), axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    np.testing.assert_allclose(sort_rows(grid.means()), sort_rows(sums / counts[:, None]), atol=1e-12)
    assert grid.counts().sum() == len(points) == grid.points_added
    with pytest.raises(MapError, match="from the map's origin"):
        grid.add(np.array([[1e6, 0.0, 0.0]]))


def test_the_build_merges_the_grid_once_for_a_short_bag(monkeypatch, drive_bag, drive, stamps) -> None:
    merged = []
    merge = VoxelGrid._merge
    monkeypatch.setattr(VoxelGrid, "_merge", lambda grid: (merged.append(len(grid._pending)), merge(grid)))
    build_map(drive_bag, fpfh_outdoor(), poses=Trajectory(stamps, drive.poses), voxel=VOXEL)
    assert [count for count in merged if count] == [SCANS]  # the scans' voxels wait in the buffer, merged at the end


def copy_map(source: Path, target: Path) -> Path:
    target.mkdir()
    for name in ("map.pcd", "map.json", "trajectory_tum.txt"):
        (target / name).write_bytes((source / name).read_bytes())
    return target


def test_the_submap_description_is_cached_beside_the_map(tmp_path, map_dir) -> None:
    folder = copy_map(map_dir, tmp_path / "map")
    config = fpfh_outdoor()
    first = describe_submaps(read_map(folder), config, layout=LAYOUT)
    assert not first.cache_hit and first.cached and first.cache_path == folder / CACHE_NPZ
    assert len(first.submaps) == 3 and [s.index for s in first.submaps] == [0, 1, 2]
    for submap in first.submaps:
        assert submap.radius == LAYOUT.radius and submap.num_points > 1000
        assert len(submap.features.keypoints) == len(submap.features.descriptors) > 100
    started = time.perf_counter()
    second = describe_submaps(read_map(folder), config, layout=LAYOUT)
    assert second.cache_hit and time.perf_counter() - started < first.seconds / 3
    for cached, described in zip(second.submaps, first.submaps):
        assert np.array_equal(cached.pose, described.pose) and cached.stamp_ns == described.stamp_ns
        assert np.array_equal(cached.features.keypoints, described.features.keypoints)
        assert np.array_equal(cached.features.descriptors, described.features.descriptors)
    with np.load(folder / CACHE_NPZ, allow_pickle=False) as arrays:
        assert all(arrays[name].dtype != object for name in arrays.files)
    assert not describe_submaps(read_map(folder), with_voxel_size(config, 0.5), layout=LAYOUT).cache_hit
    assert not describe_submaps(read_map(folder), config, layout=SubmapLayout(spacing=3.0, radius=20.0)).cache_hit


def test_a_changed_map_or_a_damaged_cache_is_described_again(tmp_path, map_dir) -> None:
    folder = copy_map(map_dir, tmp_path / "map")
    config = fpfh_outdoor()
    assert not describe_submaps(read_map(folder), config, layout=LAYOUT).cache_hit
    (folder / CACHE_NPZ).write_bytes(b"not a zip")
    assert not describe_submaps(read_map(folder), config, layout=LAYOUT).cache_hit
    assert describe_submaps(read_map(folder), config, layout=LAYOUT).cache_hit
    from dbenet_core.io_pcd import write_pcd

    points = read_map(folder).points
    write_pcd(folder / "map.pcd", points[: len(points) - 10])
    assert not describe_submaps(read_map(folder), config, layout=LAYOUT).cache_hit


def test_map_describe_caches_the_submaps_for_the_next_run(tmp_path, drive_bag, tum_poses, capsys) -> None:
    arguments = ["map", str(drive_bag), "--out", str(tmp_path / "map"), "--poses", str(tum_poses), "--descriptor",
                 "fpfh", "--describe", "--submap-spacing", "1.5", "--submap-radius", "20", "--no-progress"]
    assert dbenet(arguments) == 0
    assert "3 submaps (fpfh) described, cached in" in capsys.readouterr().out
    assert dbenet([*arguments, "--overwrite"]) == 0  # the same map, byte for byte: the cache holds
    assert "3 submaps (fpfh) read from" in capsys.readouterr().out
    assert dbenet([*arguments, "--overwrite", "--submap-radius", "0.5"]) == 2
    assert "radius > spacing / 2" in capsys.readouterr().err


def test_the_cache_key_follows_the_model_files(tmp_path, map_dir) -> None:
    weights, metadata = tmp_path / "model.safetensors", tmp_path / "model.json"
    weights.write_bytes(b"weights v1")
    metadata.write_text("{}")
    config = preset("outdoor")
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, model=str(tmp_path / "model")))
    prior_map = read_map(map_dir)
    before = cache_key(prior_map, config, LAYOUT)
    weights.write_bytes(b"weights v2")
    after = cache_key(prior_map, config, LAYOUT)
    assert before["model_sha256"]["weights"] != after["model_sha256"]["weights"]
    assert before["model_sha256"]["metadata"] == after["model_sha256"]["metadata"]
    threads = config.replace(descriptor=dataclasses.replace(config.descriptor, threads=1))
    assert cache_key(prior_map, threads, LAYOUT) == after  # the thread count does not change the description


def test_a_map_made_elsewhere_reads_but_has_no_submaps(tmp_path) -> None:
    from dbenet_core.io_pcd import write_pcd

    write_pcd(tmp_path / "other.pcd", np.random.default_rng(0).uniform(0, 10, (100, 3)) + OFFSET)
    prior_map = read_map(tmp_path / "other.pcd")
    assert isinstance(prior_map, PriorMap) and prior_map.frame == "map" and prior_map.trajectory is None
    with pytest.raises(MapError, match="no trajectory_tum.txt"):
        describe_submaps(prior_map, fpfh_outdoor())


def run_map(arguments: list[str], capsys) -> tuple[int, str]:
    code = dbenet(["map", *arguments, "--no-progress"])
    return code, capsys.readouterr().err


def test_bad_input_gives_one_line_and_exit_code_2(tmp_path, drive_bag, drive, stamps, map_dir, capsys) -> None:
    out = str(tmp_path / "out")
    code, err = run_map([str(tmp_path / "absent"), "--out", out], capsys)
    assert code == 2 and "bag not found" in err
    code, err = run_map([str(drive_bag), "--out", out, "--topic", "/nothing"], capsys)
    assert code == 2 and "no topic '/nothing'" in err
    code, err = run_map([str(drive_bag), "--out", out, "--topic", "/truth"], capsys)
    assert code == 2 and "not a PointCloud2 topic" in err
    write_tum(tmp_path / "half.txt", Trajectory(stamps[:3], drive.poses[:3]))
    code, err = run_map([str(drive_bag), "--out", out, "--poses", str(tmp_path / "half.txt")], capsys)
    assert code == 2 and "has no pose at cloud 3" in err
    write_poses(tmp_path / "short_kitti.txt", drive.poses[:2])
    code, err = run_map([str(drive_bag), "--out", out, "--poses", str(tmp_path / "short_kitti.txt")], capsys)
    assert code == 2 and "has 2 poses for the bag's 6 clouds" in err
    (tmp_path / "garbage.txt").write_text("not poses\n")
    code, err = run_map([str(drive_bag), "--out", out, "--poses", str(tmp_path / "garbage.txt")], capsys)
    assert code == 2 and "garbage.txt" in err
    code, err = run_map([str(drive_bag), "--out", str(map_dir), "--poses", str(tmp_path / "half.txt")], capsys)
    assert code == 2 and "already holds a map.pcd" in err
    code, err = run_map([str(drive_bag), "--out", str(tmp_path / "half.txt")], capsys)
    assert code == 2 and "is a file" in err
    code, err = run_map([str(drive_bag), "--out", out, "--pose-topic", "/points"], capsys)
    assert code == 2 and "pose topic carries one of" in err
    assert not (tmp_path / "out" / "map.pcd").exists()
    assert "Traceback" not in err


def test_a_damaged_map_folder_is_refused(tmp_path, map_dir) -> None:
    folder = copy_map(map_dir, tmp_path / "map")
    with pytest.raises(MapError, match="no map at"):
        read_map(tmp_path)
    (folder / "map.json").write_text("{")
    with pytest.raises(MapError, match="map.json is not valid JSON"):
        read_map(folder)


def test_a_real_walk_maps_from_its_kitti_poses(tmp_path, shared_data) -> None:
    from dbenet_core.datasets.kitti import KittiSequence
    from dbenet_ros.kitti2bag import convert

    walk = shared_data / "train" / "hilti_os0_rate"
    convert(KittiSequence.from_dir(walk, walk / "poses.txt"), tmp_path / "bag")
    build = build_map(tmp_path / "bag", preset("outdoor"), poses=read_trajectory(walk / "poses.txt"), voxel=0.2)
    assert len(build.trajectory) == build.clouds_read == 90 and build.frame == "map"
    # the 37 m walk's 7.07 million points in range make 96,544 voxels of 0.2 m (2026-12-23)
    assert build.points_read > 7e6 and 9e4 < len(build.points) < 1e5
    topic = build_map(tmp_path / "bag", preset("outdoor"), pose_topic="/kitti/ground_truth/pose", voxel=0.2)
    assert topic.frame == "world" and abs(len(topic.points) - len(build.points)) < 0.001 * len(build.points)
    write_map(tmp_path / "map", build)
    assert np.array_equal(read_map(tmp_path / "map").points, build.points)
