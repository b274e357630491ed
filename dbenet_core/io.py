"""Point-cloud and transform files: read ``.ply .pcd .npy .bin`` clouds, write ``.ply``, read 4x4 matrices.

All clouds are returned as ``float32`` arrays of shape ``[N, 3]`` in metres, in the frame the file
stores them in. Nothing is dropped silently: non-finite points are returned as they are (the
registration rejects them with a clear message), and a file that cannot be read raises
:class:`PointCloudIOError` naming the file and the problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbenet_core.errors import InputError
from dbenet_core.geometry import nearest_rotation

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".bin")
ROTATION_TOLERANCE = 1e-2


class PointCloudIOError(InputError):
    """A point-cloud or transform file is missing, malformed or of an unsupported type."""


def read_points(path: str | Path) -> np.ndarray:
    """Read a point cloud file into a ``[N, 3]`` float32 array (metres, the file's own frame).

    ``.ply`` / ``.pcd`` are read with Open3D; ``.npy`` must hold an ``N x C`` numeric array with
    ``C >= 3`` (the first three columns are x, y, z); ``.bin`` is a KITTI velodyne scan
    (float32 x, y, z, reflectance).
    """
    path = Path(path)
    if not path.is_file():
        raise PointCloudIOError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _xyz_columns(_load_npy(path), path)
    if suffix == ".bin":
        return _read_kitti_bin(path)
    if suffix in (".ply", ".pcd"):
        return _read_open3d(path)
    raise PointCloudIOError(f"{path}: unsupported point-cloud type {suffix!r}; expected one of {POINT_CLOUD_SUFFIXES}")


def write_points(path: str | Path, points: np.ndarray) -> Path:
    """Write ``[N, 3]`` points (metres) to a binary ``.ply`` file; returns the path written."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise PointCloudIOError(f"{path}: can only write .ply files")
    xyz = _xyz_columns(np.asarray(points), path)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise PointCloudIOError(f"{path}: Open3D could not write the file")
    return path


def read_transform(path: str | Path) -> np.ndarray:
    """Read a 4x4 rigid transform from a text file (``#`` comments allowed; 16 numbers or a 3x4
    KITTI row) or from ``.npy``; returns float64 ``[4, 4]`` with the rotation block projected onto
    the nearest rotation (files such as the 3DMatch demo's ``gt.npy`` are orthonormal only to about
    1e-4, which alone reads as a 0.6 degree rotation error). A rotation block farther than
    ``ROTATION_TOLERANCE`` from orthonormal, or a reflection, raises :class:`PointCloudIOError`."""
    path = Path(path)
    if not path.is_file():
        raise PointCloudIOError(f"{path}: no such file")
    if path.suffix.lower() == ".npy":
        values = _load_npy(path)
    else:
        try:
            values = np.loadtxt(path, comments="#", dtype=np.float64)
        except ValueError as error:
            raise PointCloudIOError(f"{path}: not a numeric matrix ({error})") from None
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size == 12:
        values = np.concatenate([values, [0.0, 0.0, 0.0, 1.0]])
    if values.size != 16:
        raise PointCloudIOError(f"{path}: expected a 4x4 (or 3x4) matrix, found {values.size} numbers")
    matrix = values.reshape(4, 4)
    if not np.all(np.isfinite(matrix)) or not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise PointCloudIOError(f"{path}: not a homogeneous transform (last row {matrix[3].tolist()})")
    rotation = matrix[:3, :3]
    deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if deviation > ROTATION_TOLERANCE or np.linalg.det(rotation) <= 0:
        raise PointCloudIOError(
            f"{path}: the 3x3 block is not a rotation (|R^T R - I| up to {deviation:.3g}, "
            f"det {np.linalg.det(rotation):.3g}; allowed {ROTATION_TOLERANCE}, det > 0)"
        )
    matrix[:3, :3] = nearest_rotation(rotation)
    return matrix


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise PointCloudIOError(f"{path}: not a readable .npy array ({error})") from None


def _xyz_columns(array: np.ndarray, path: Path) -> np.ndarray:
    if array.ndim != 2 or array.shape[1] < 3:
        raise PointCloudIOError(f"{path}: expected an N x 3 (or more columns) array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise PointCloudIOError(f"{path}: expected a numeric array, got dtype {array.dtype}")
    return np.ascontiguousarray(array[:, :3], dtype=np.float32)


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise PointCloudIOError(f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each)")
    return _xyz_columns(np.fromfile(path, dtype=np.float32).reshape(-1, 4), path)


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points)
    if len(points) == 0:
        raise PointCloudIOError(f"{path}: no points could be read (empty or malformed {path.suffix} file)")
    return points.astype(np.float32)
