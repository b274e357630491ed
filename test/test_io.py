"""dbenet_core.io: point-cloud and transform files read and written, bad files refused with a named reason."""

from __future__ import annotations

import numpy as np
import pytest

from dbenet_core.geometry import make_transform, transform_errors
from dbenet_core.io import PointCloudIOError, read_points, read_transform, write_points

from terrain import KNOWN_MOTION


def test_read_points_formats_round_trip(tmp_path):
    points = np.random.default_rng(0).random((50, 3)).astype(np.float32)
    np.save(tmp_path / "cloud.npy", np.hstack([points, np.ones((50, 2), np.float32)]))
    np.hstack([points, np.zeros((50, 1), np.float32)]).tofile(tmp_path / "scan.bin")
    write_points(tmp_path / "cloud.ply", points)
    import open3d as o3d

    o3d.io.write_point_cloud(str(tmp_path / "cloud.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))))
    for name in ("cloud.npy", "scan.bin", "cloud.ply", "cloud.pcd"):
        read = read_points(tmp_path / name)
        assert read.dtype == np.float32 and read.shape == (50, 3), name
        np.testing.assert_allclose(read, points, atol=1e-6, err_msg=name)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.ply", None, "no such file"),
        ("cloud.xyz", b"1 2 3\n", "unsupported point-cloud type"),
        ("flat.npy", np.zeros(6), "N x 3"),
        ("text.npy", np.array([["a", "b", "c"]]), "numeric"),
        ("broken.npy", b"not numpy", "not a readable .npy"),
        ("short.bin", b"\0" * 20, "not a whole number of KITTI points"),
        ("empty.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "no points"),
    ],
)
def test_read_points_rejects_bad_files_with_a_named_reason(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        np.save(path, content)
    with pytest.raises(PointCloudIOError, match=message) as error:
        read_points(path)
    assert name in str(error.value)


def test_read_transform_accepts_4x4_and_kitti_rows_and_rejects_others(tmp_path):
    (tmp_path / "full.txt").write_text("# comment\n" + "\n".join(" ".join(map(str, row)) for row in KNOWN_MOTION))
    (tmp_path / "row.txt").write_text(" ".join(map(str, KNOWN_MOTION[:3].ravel())))
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    np.testing.assert_allclose(read_transform(tmp_path / "full.txt"), KNOWN_MOTION)
    np.testing.assert_allclose(read_transform(tmp_path / "row.txt"), KNOWN_MOTION)
    with pytest.raises(PointCloudIOError, match="expected a 4x4"):
        read_transform(tmp_path / "bad.txt")


def test_read_transform_projects_nearly_orthonormal_rotations_and_rejects_others(tmp_path):
    rounded = KNOWN_MOTION.copy()
    rounded[:3, :3] += np.random.default_rng(0).normal(scale=1e-4, size=(3, 3))
    np.save(tmp_path / "rounded.npy", rounded)
    projected = read_transform(tmp_path / "rounded.npy")
    np.testing.assert_allclose(projected[:3, :3].T @ projected[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(projected[:3, :3]) == pytest.approx(1.0)
    assert transform_errors(projected, KNOWN_MOTION)[0] < 0.05
    np.testing.assert_array_equal(projected[:3, 3], KNOWN_MOTION[:3, 3])
    for name, block in (("scaled", 2.0 * np.eye(3)), ("mirrored", np.diag([1.0, 1.0, -1.0]))):
        np.save(tmp_path / f"{name}.npy", make_transform(block, np.zeros(3)))
        with pytest.raises(PointCloudIOError, match="not a rotation"):
            read_transform(tmp_path / f"{name}.npy")
