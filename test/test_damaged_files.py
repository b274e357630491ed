"""No silent corruption: point-cloud files cut short, `dbenet register` arguments checked before the
work, kitti2bag leaving nothing behind. Real files (3DMatch, KITTI) written with the project's own
writers and then damaged, plus synthetic variants."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dbenet_core.cli import main as dbenet_main
from dbenet_core.datasets.kitti import KittiSequence
from dbenet_core.io import read_points, write_points
from dbenet_core.io_records import PointCloudIOError
from dbenet_core.synthetic import generate_drive, write_kitti_sequence
from dbenet_ros.kitti2bag import main as kitti2bag_main
from msg_tools.bags import iter_pointclouds

KITTI_SCANS = Path("kitti") / "seq00_000000_000001"


@pytest.fixture
def real_ply(shared_data: Path, tmp_path: Path) -> Path:
    fragment = shared_data / "3dmatch" / "redkitchen_0_5" / "cloud_bin_0.npy"
    if not fragment.is_file():
        pytest.skip(f"3DMatch fragment not found at {fragment}")
    return write_points(tmp_path / "cloud_bin_0.ply", np.load(fragment)[:, :3])


@pytest.fixture
def synthetic_ply(tmp_path: Path) -> Path:
    return write_points(tmp_path / "synthetic.ply", np.random.default_rng(0).uniform(-2, 2, (2000, 3)))


@pytest.mark.parametrize("cloud", ["real_ply", "synthetic_ply"])
def test_a_binary_ply_cut_in_half_is_refused_not_padded_with_zeros(cloud: str, request, capsys) -> None:
    path = request.getfixturevalue(cloud)
    whole = read_points(path)
    os.truncate(path, path.stat().st_size // 2)
    with pytest.raises(PointCloudIOError, match=f"cut short: its header gives {len(whole)} points"):
        read_points(path)
    assert dbenet_main(["register", str(path), str(path), "--descriptor", "fpfh"]) == 2
    assert "cut short" in capsys.readouterr().err


def test_an_ascii_ply_with_inf_reports_the_right_count_of_bad_points(tmp_path: Path, capsys) -> None:
    points = np.random.default_rng(1).uniform(-1, 1, (50, 3))
    rows = [" ".join(f"{value:.6f}" for value in point) for point in points]
    rows[3], rows[10], rows[20] = "inf 0.5 0.5", "1.0 -inf nan", "0.1 0.2 Infinity"
    path = tmp_path / "ascii.ply"
    header = ["ply", "format ascii 1.0", "element vertex 50", "property float x", "property float y",
              "property float z", "end_header"]
    path.write_text("\n".join(header + rows) + "\n")
    read = read_points(path)
    assert read.shape == (50, 3) and int((~np.isfinite(read).all(axis=1)).sum()) == 3
    np.testing.assert_allclose(read[0], points[0], atol=1e-6)
    assert dbenet_main(["register", str(path), str(path), "--descriptor", "fpfh"]) == 2
    assert "3 of 50 points have NaN or infinite coordinates" in capsys.readouterr().err
    path.write_text("\n".join(header + rows[:30]) + "\n")
    with pytest.raises(PointCloudIOError, match="header gives 50 points, the file holds 30 lines"):
        read_points(path)


def test_a_directory_given_as_a_cloud_is_named_as_one(tmp_path: Path, capsys) -> None:
    with pytest.raises(PointCloudIOError, match="is a directory"):
        read_points(tmp_path)
    assert dbenet_main(["register", str(tmp_path), str(tmp_path / "missing.ply")]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_register_arguments_are_checked_before_the_work(synthetic_ply: Path, tmp_path: Path, capsys) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    cases = [
        (["--voxel", "1e-9"], "too small for the source cloud's extent of"),
        (["--out", str(tmp_path / "aligned.txt")], "can only write .ply files"),
        (["--out", str(a_file / "aligned.ply")], "is a file, not a folder"),
        (["--out", str(folder)], "is a directory"),
    ]
    for extra, message in cases:
        assert dbenet_main(["register", str(synthetic_ply), str(synthetic_ply), "--descriptor", "fpfh", *extra]) == 2
        captured = capsys.readouterr()
        assert message in captured.err and captured.out == "", (extra, captured)


def test_register_prints_the_result_before_writing_the_aligned_cloud(synthetic_ply: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "new" / "aligned.ply"
    assert dbenet_main(["register", str(synthetic_ply), str(synthetic_ply), "--descriptor", "fpfh", "--voxel", "0.1",
                        "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith("accepted")
    np.testing.assert_allclose(read_points(out), read_points(synthetic_ply), atol=1e-4)


@pytest.fixture
def real_kitti_sequence(shared_data: Path, tmp_path: Path) -> Path:
    source = shared_data / KITTI_SCANS
    if not source.is_dir():
        pytest.skip(f"KITTI scans not found at {source}")
    sequence = tmp_path / "sequences" / "00"
    (sequence / "velodyne").mkdir(parents=True)
    for name in ("000000.bin", "000001.bin"):
        shutil.copyfile(source / name, sequence / "velodyne" / name)
    (sequence / "times.txt").write_text("0.0\n0.1\n")
    shutil.copyfile(source / "calib_Tr_velo_to_cam.txt", sequence / "calib.txt")
    return sequence


@pytest.fixture
def synthetic_kitti_sequence(tmp_path: Path) -> Path:
    return write_kitti_sequence(generate_drive(num_scans=2, seed=3), tmp_path / "synthetic").sequence_dir


@pytest.mark.parametrize("sequence", ["real_kitti_sequence", "synthetic_kitti_sequence"])
def test_kitti2bag_leaves_nothing_behind_on_a_truncated_scan(sequence: str, request, tmp_path: Path, capsys) -> None:
    folder = request.getfixturevalue(sequence)
    scan = sorted((folder / "velodyne").glob("*.bin"))[1]
    os.truncate(scan, scan.stat().st_size - 7)
    bag = tmp_path / "out_bag"
    assert kitti2bag_main([str(folder), str(bag)]) == 2
    assert "not a multiple of 16" in capsys.readouterr().err
    assert list(tmp_path.glob("*out_bag*")) == [], "no bag and no partial bag left"


@pytest.mark.parametrize("sequence", ["real_kitti_sequence", "synthetic_kitti_sequence"])
def test_kitti2bag_skips_an_empty_scan_with_a_warning_and_a_count(sequence: str, request, tmp_path: Path, capsys) -> None:
    folder = request.getfixturevalue(sequence)
    first, second = sorted((folder / "velodyne").glob("*.bin"))[:2]
    expected = KittiSequence.from_dir(folder).scan(0)
    os.truncate(second, 0)
    bag = tmp_path / "bag"
    assert kitti2bag_main([str(folder), str(bag)]) == 0
    captured = capsys.readouterr()
    assert "skipped 1 empty scans" in captured.out and f"{second} is empty" in captured.err
    (cloud,) = iter_pointclouds(bag)
    np.testing.assert_array_equal(cloud.cloud.xyz, expected[:, :3])


@pytest.mark.parametrize("suffix", [".pcd", ".npy", ".bin"])
def test_every_reader_refuses_a_file_cut_short(tmp_path: Path, suffix: str) -> None:
    import open3d as o3d

    points = np.random.default_rng(4).uniform(-3, 3, (1000, 4)).astype(np.float32)
    path = tmp_path / f"cloud{suffix}"
    if suffix == ".pcd":
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=False)
    elif suffix == ".npy":
        np.save(path, points)
    else:
        points.tofile(path)
    np.testing.assert_allclose(read_points(path), points[:, :3], atol=1e-6)
    os.truncate(path, path.stat().st_size // 2 + 3)
    with pytest.raises(PointCloudIOError):
        read_points(path)


def test_kitti2bag_stopped_by_sigterm_leaves_nothing_behind(tmp_path: Path) -> None:
    sequence = write_kitti_sequence(generate_drive(num_scans=30, seed=3), tmp_path / "long").sequence_dir
    bag = tmp_path / "out_bag"
    process = subprocess.Popen([sys.executable, "-m", "dbenet_ros.kitti2bag", str(sequence), str(bag)],
                               cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / ".out_bag.partial").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 143 and "interrupted" in stderr and "Traceback" not in stderr, stderr
    assert list(tmp_path.glob("*out_bag*")) == []


def test_pcd_files_are_read_here_and_a_malformed_header_is_refused_not_crashed_on(tmp_path: Path) -> None:
    """Open3D 0.20 dies with a segmentation fault on a PCD whose COUNT is not a number and whose DATA
    is unknown (found by fuzzing the headers)."""
    import open3d as o3d

    points = np.random.default_rng(5).uniform(-3, 3, (300, 3))
    ascii_pcd = tmp_path / "ascii.pcd"
    assert o3d.io.write_point_cloud(str(ascii_pcd), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)),
                                    write_ascii=True)
    np.testing.assert_allclose(read_points(ascii_pcd), points, atol=1e-5)
    header = ascii_pcd.read_text().split("DATA ascii\n")[0]
    broken = tmp_path / "broken.pcd"
    broken.write_text(header.replace("COUNT 1 1 1", "COUNT 1 ascii 1") + "DATA element\n" + "x" * 3600)
    with pytest.raises(PointCloudIOError, match="malformed PCD header"):
        read_points(broken)
    lines = ascii_pcd.read_text().splitlines()
    ascii_pcd.write_text("\n".join(lines[:-100]) + "\n")
    with pytest.raises(PointCloudIOError, match="header gives 300 points, the file holds 200 lines"):
        read_points(ascii_pcd)
