"""dbenet_core.io: point-cloud and transform files read and written, bad files refused with a named reason."""

from __future__ import annotations

import logging
import os
import struct

import numpy as np
import pytest

from dbenet_core.config import RefineConfig
from dbenet_core.geometry import invert_transform, make_transform, transform_errors
from dbenet_core.io import read_cloud, read_points, read_transform, write_points
from dbenet_core.io_records import PointCloudIOError
from dbenet_core.registration import register

from terrain import KNOWN_MOTION, fpfh_config, terrain_pair  # noqa: F401 (terrain_pair: a fixture)


def test_read_points_formats_round_trip(tmp_path):
    points = np.random.default_rng(0).random((50, 3)).astype(np.float32)
    np.save(tmp_path / "cloud.npy", np.hstack([points, np.ones((50, 2), np.float32)]))
    np.hstack([points, np.zeros((50, 1), np.float32)]).tofile(tmp_path / "scan.bin")
    write_points(tmp_path / "cloud.ply", points)
    import open3d as o3d

    o3d.io.write_point_cloud(str(tmp_path / "cloud.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64))))
    for name in ("cloud.npy", "scan.bin", "cloud.ply", "cloud.pcd"):
        read = read_points(tmp_path / name)
        assert read.dtype == np.float64 and read.shape == (50, 3), name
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


PLY_VERTEX = ["property float x", "property float y", "property float z", "property float intensity"]


def write_ply(path, fmt: str, vertices: np.ndarray, before: str | None = None, note_after: str | None = None):
    """A PLY of float x, y, z, intensity per vertex (``fmt`` ascii or binary_little_endian), with an
    element ahead of the vertices (``before``: "triangles" or "polygons", a face list element, or
    "camera", two scalars) and a comment and an obj_info line after the property ``note_after``."""
    properties = []
    for line in PLY_VERTEX:
        properties += [line] + (["comment between properties", "obj_info legal here"] if line.endswith(f" {note_after}") else [])
    faces = [[0, 1, 2] + ([3] if before == "polygons" and index % 2 else []) for index in range(300)]
    header, body = ["ply", f"format {fmt} 1.0"], b""
    if before in ("triangles", "polygons"):
        header += ["element face 300", "property list uchar int vertex_indices"]
        body = ("".join(" ".join(map(str, [len(face)] + face)) + "\n" for face in faces).encode() if fmt == "ascii"
                else b"".join(struct.pack(f"<B{len(face)}i", len(face), *face) for face in faces))
    elif before == "camera":
        header += ["element camera 2", "property float view_px", "property double scale"]
        body = b"0.5 1.25\n0.5 1.25\n" if fmt == "ascii" else struct.pack("<fd", 0.5, 1.25) * 2
    header += [f"element vertex {len(vertices)}"] + properties + ["end_header"]
    records = np.column_stack([vertices, np.arange(len(vertices))]).astype("<f4")
    body += "".join(" ".join(map(repr, row)) + "\n" for row in records.tolist()).encode() if fmt == "ascii" else records.tobytes()
    path.write_bytes(("\n".join(header) + "\n").encode() + body)
    return path


PCD_FIELDS = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4")])


def write_pcd(path, points: np.ndarray, data: str = "binary", height: int = 1):
    """A PCD as PCL writes one: float64 x, y, z and a float32 intensity, ``len(points) / height``
    wide; ``binary_compressed`` data is stored field by field as LZF literal runs (valid LZF)."""
    records = np.zeros(len(points), PCD_FIELDS)
    for axis, name in enumerate("xyz"):
        records[name] = points[:, axis]
    records["intensity"] = np.arange(len(points))
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 8 8 8 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {len(points) // height}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA {data}\n")
    if data == "ascii":
        body = "".join(" ".join(map(repr, record)) + "\n" for record in records.tolist()).encode()
    elif data == "binary":
        body = records.tobytes()
    else:
        raw = b"".join(records[name].tobytes() for name in PCD_FIELDS.names)
        runs = b"".join(bytes([len(raw[at:at + 32]) - 1]) + raw[at:at + 32] for at in range(0, len(raw), 32))
        body = struct.pack("<II", len(runs), len(raw)) + runs
    path.write_bytes(header.encode() + body)
    return path


def test_a_pair_in_utm_coordinates_read_from_ply_and_pcd_registers_as_near_the_origin(tmp_path, terrain_pair):
    """float32 holds y = 5e6 m to 0.5 m: the readers keep float64, and the moved pair registers
    (seen from the moved frame) as the pair near the origin."""
    config = fpfh_config(refine=RefineConfig(method="point_to_plane"))
    offset = np.array([1.0e6, 5.0e6, 100.0])
    shift = make_transform(np.eye(3), offset)
    near = register(*terrain_pair, config)
    moved = [points.astype(np.float64) + offset for points in terrain_pair]
    for suffix in (".ply", ".pcd"):
        paths = [tmp_path / f"{role}{suffix}" for role in ("source", "target")]
        for path, points in zip(paths, moved):
            (write_points if suffix == ".ply" else write_pcd)(path, points)
        source, target = (read_points(path) for path in paths)
        assert source.dtype == np.float64 and np.abs(source - moved[0]).max() < 1e-6, suffix
        far = register(source, target, config)
        rotation_error, translation_error = transform_errors(invert_transform(shift) @ far.transformation @ shift,
                                                             near.transformation)
        assert far.accepted and rotation_error < 1e-3 and translation_error < 1e-3, (suffix, rotation_error, translation_error)


def test_write_pcd_keeps_utm_coordinates_bit_for_bit_and_open3d_tensor_io_reads_them(tmp_path):
    import open3d as o3d

    from dbenet_core.io_pcd import write_pcd as write_float64_pcd

    points = np.random.default_rng(0).uniform(-50, 50, (500, 3)) + [5.0e5, 5.0e6, 100.0]
    write_float64_pcd(tmp_path / "map.pcd", points)
    assert np.array_equal(read_points(tmp_path / "map.pcd"), points)
    assert np.array_equal(o3d.t.io.read_point_cloud(str(tmp_path / "map.pcd")).point.positions.numpy(), points)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
@pytest.mark.parametrize("note_after", ["z", "x"])
def test_a_comment_between_ply_vertex_properties_does_not_end_them(tmp_path, fmt, note_after):
    vertices = np.random.default_rng(2).uniform(-3, 3, (200, 3)).astype(np.float32)
    read = read_points(write_ply(tmp_path / "noted.ply", fmt, vertices, note_after=note_after))
    np.testing.assert_array_equal(read, vertices)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
@pytest.mark.parametrize("before", ["triangles", "polygons", "camera"])
def test_a_ply_with_an_element_before_its_vertices_is_read_and_refused_when_cut(tmp_path, fmt, before):
    vertices = np.random.default_rng(3).uniform(-3, 3, (200, 3)).astype(np.float32)
    path = write_ply(tmp_path / "mesh.ply", fmt, vertices, before=before)
    np.testing.assert_array_equal(read_points(path), vertices)
    os.truncate(path, path.stat().st_size // 2)
    with pytest.raises(PointCloudIOError, match="cut short") as error:
        read_points(path)
    assert str(path) in str(error.value)


def test_a_compressed_pcd_is_read_and_refused_when_its_count_exceeds_its_data(tmp_path):
    import open3d as o3d

    flat = np.column_stack([np.stack(np.meshgrid(np.arange(10), np.arange(6)), -1).reshape(-1, 2) * 0.01, np.zeros(60)])
    points = np.concatenate([flat, np.random.default_rng(4).uniform(-3, 3, (40, 3))])  # the grid compresses
    path = tmp_path / "compressed.pcd"
    assert o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), compressed=True)
    assert b"DATA binary_compressed" in path.read_bytes()
    np.testing.assert_allclose(read_points(path), points, atol=1e-6)
    whole = path.read_bytes()
    path.write_bytes(whole.replace(b"WIDTH 100\n", b"WIDTH 101\n").replace(b"POINTS 100\n", b"POINTS 101\n"))
    with pytest.raises(PointCloudIOError, match="header gives 101 points of 12 bytes") as error:
        read_points(path)
    assert str(path) in str(error.value)
    path.write_bytes(whole[: len(whole) - 40])
    with pytest.raises(PointCloudIOError, match="cut short"):
        read_points(path)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_an_organised_pcd_with_nan_rows_loses_them_and_says_how_many(tmp_path, caplog, data):
    """An OpenNI / PCL organised cloud (40 x 30, rows without returns are NaN): the finite points
    are kept, the dropped ones counted; a cloud with fewer finite points than a RANSAC sample is refused."""
    grid = np.random.default_rng(5).uniform(-3, 3, (30, 40, 3))
    grid[[0, 1, 7, 29]] = np.nan
    grid[12, 5, 2] = np.inf
    path = write_pcd(tmp_path / "organised.pcd", grid.reshape(-1, 3), data, height=30)
    finite = np.isfinite(grid).all(axis=-1).reshape(-1)
    cloud = read_cloud(path)
    assert cloud.num_dropped == 161 and cloud.points.dtype == np.float64
    np.testing.assert_array_equal(cloud.points, grid.reshape(-1, 3)[finite])
    with caplog.at_level(logging.WARNING, logger="dbenet_core.io"):
        np.testing.assert_array_equal(read_points(path), cloud.points)
    assert f"{path}: dropped 161 of 1200 points with NaN or infinite coordinates" in caplog.text
    grid[2:] = np.nan
    grid[0, :2] = 0.0
    write_pcd(path, grid.reshape(-1, 3), data, height=30)
    with pytest.raises(PointCloudIOError, match="only 2 of 1200 points are finite"):
        read_points(path)
