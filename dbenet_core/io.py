"""Point-cloud and transform files: read ``.ply .pcd .npy .bin`` clouds, write ``.ply``, read 4x4 matrices.

All clouds are returned as ``float64`` arrays of shape ``[N, 3]`` in metres, in the frame the file
stores them in (float32 would hold map or UTM coordinates, y = 5e6 m, only to 0.5 m; the pipeline
centres a cloud in float64 before any float32 stage). Nothing is invented silently: a file that
cannot be read, or holds fewer points than its header says (a PLY / PCD cut short: Open3D would pad
it with zeros), raises :class:`PointCloudIOError` naming the file and the problem. Non-finite
points of a ``.ply .npy .bin`` are returned as they are (the registration rejects them with a
clear message); those of a ``.pcd`` are PCL's mark of a missing return (organised clouds, rows
without returns) and are dropped, counted in :attr:`CloudFile.num_dropped` and logged as a warning.
The PLY and PCD parsers live in :mod:`dbenet_core.io_ply` and :mod:`dbenet_core.io_pcd`, on the
header and record readers of :mod:`dbenet_core.io_records`.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.config import RansacConfig
from dbenet_core.geometry import nearest_rotation
from dbenet_core.io_records import PointCloudIOError

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".bin")
MIN_FINITE_POINTS = RansacConfig.ransac_n
"""A cloud with fewer finite points than the smallest RANSAC sample can never be registered."""
ROTATION_TOLERANCE = 1e-2
logger = logging.getLogger(__name__)


@dataclass
class CloudFile:
    """The points of a cloud file, ``[N, 3]`` float64 metres in the file's own frame, and
    ``num_dropped``, how many of its points were left out for NaN or infinite coordinates."""

    points: np.ndarray
    num_dropped: int = 0


def read_cloud(path: str | Path) -> CloudFile:
    """Read a point cloud file (see :func:`read_points`) with the count of points dropped."""
    path = _existing_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return CloudFile(_xyz_columns(_load_npy(path), path))
    if suffix == ".bin":
        return CloudFile(_read_kitti_bin(path))
    if suffix == ".ply":
        from dbenet_core.io_ply import read_ply

        return CloudFile(read_ply(path))
    if suffix == ".pcd":
        from dbenet_core.io_pcd import read_pcd

        return _finite_points(path, read_pcd(path))
    raise PointCloudIOError(f"{path}: unsupported point-cloud type {suffix!r}; expected one of {POINT_CLOUD_SUFFIXES}")


def read_points(path: str | Path) -> np.ndarray:
    """Read a point cloud file into a ``[N, 3]`` float64 array (metres, the file's own frame).

    ``.ply`` / ``.pcd`` are parsed here (header checked whole, every count against the data; PLY
    with list properties in its vertex element through Open3D with the count checked); ``.npy``
    must hold an ``N x C`` numeric array with ``C >= 3`` (the first three columns are x, y, z);
    ``.bin`` is a KITTI velodyne scan (float32 x, y, z, reflectance). A ``.pcd``'s non-finite
    points are dropped with a warning on the ``dbenet_core.io`` logger (:func:`read_cloud` returns
    their count).
    """
    cloud = read_cloud(path)
    if cloud.num_dropped:
        logger.warning("%s: dropped %d of %d points with NaN or infinite coordinates", path, cloud.num_dropped,
                       cloud.num_dropped + len(cloud.points))
    return cloud.points


def _finite_points(path: Path, points: np.ndarray) -> CloudFile:
    """``points`` without the rows whose x, y or z is NaN or infinite, and their count;
    PointCloudIOError when fewer than :data:`MIN_FINITE_POINTS` remain."""
    finite = np.isfinite(points).all(axis=1)
    kept = int(np.count_nonzero(finite))
    if kept < MIN_FINITE_POINTS:
        raise PointCloudIOError(f"{path}: only {kept} of {len(points)} points are finite "
                                f"(at least {MIN_FINITE_POINTS} needed to register)")
    return CloudFile(points if kept == len(points) else points[finite], len(points) - kept)


def write_points(path: str | Path, points: np.ndarray) -> Path:
    """Write ``[N, 3]`` points (metres) to a binary ``.ply`` file; returns the path written."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise PointCloudIOError(f"{path}: can only write .ply files")
    xyz = _xyz_columns(np.asarray(points), path)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise PointCloudIOError(f"{path}: cannot create its folder ({error.strerror or error})") from None
    if not o3d.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise PointCloudIOError(f"{path}: Open3D could not write the file")
    return path


def check_output_ply(path: str | Path) -> Path:
    """Check, before any work, that ``path`` can be written by :func:`write_points`: a ``.ply`` name,
    not a folder, under a folder that exists (or can be created) and is writable."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise PointCloudIOError(f"{path}: can only write .ply files")
    if path.is_dir():
        raise PointCloudIOError(f"{path}: is a directory, not a file to write")
    if (reason := unwritable_reason(path.parent)) is not None:
        raise PointCloudIOError(f"{path}: cannot be written, {reason}")
    return path


def unwritable_reason(folder: str | Path) -> str | None:
    """Why ``folder`` (existing or to be created) cannot hold new files, or None when it can: its
    nearest existing ancestor must be a writable folder. Checks only; creates nothing."""
    ancestor = Path(folder)
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{ancestor} is a file, not a folder"
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f"{ancestor} is not writable"
    return None


def read_transform(path: str | Path) -> np.ndarray:
    """Read a 4x4 rigid transform from a text file (``#`` comments allowed; 16 numbers or a 3x4
    KITTI row) or from ``.npy``; returns float64 ``[4, 4]`` with the rotation block projected onto
    the nearest rotation (files such as the 3DMatch demo's ``gt.npy`` are orthonormal only to about
    1e-4, which alone reads as a 0.6 degree rotation error). A rotation block farther than
    ``ROTATION_TOLERANCE`` from orthonormal, or a reflection, raises :class:`PointCloudIOError`."""
    path = _existing_file(path)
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


def _existing_file(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        raise PointCloudIOError(f"{path}: is a directory, not a file")
    if not path.is_file():
        raise PointCloudIOError(f"{path}: no such file")
    return path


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
    return np.ascontiguousarray(array[:, :3], dtype=np.float64)


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise PointCloudIOError(f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each)")
    return _xyz_columns(np.fromfile(path, dtype=np.float32).reshape(-1, 4), path)
