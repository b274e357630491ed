"""Point-cloud and transform files: read ``.ply .pcd .npy .bin`` clouds, write ``.ply``, read 4x4 matrices.

All clouds are returned as ``float32`` arrays of shape ``[N, 3]`` in metres, in the frame the file
stores them in. Nothing is dropped or invented silently: non-finite points are returned as they are
(the registration rejects them with a clear message); a file that cannot be read, or holds fewer
points than its header says (a PLY / PCD cut short: Open3D would pad it with zeros), raises
:class:`PointCloudIOError` naming the file and the problem.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dbenet_core.errors import InputError
from dbenet_core.geometry import nearest_rotation

POINT_CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".bin")
HEADER_LIMIT = 65536  # bytes searched for the end of a PLY / PCD header
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
             "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
             "double": "f8", "float64": "f8"}
PLY_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">"}
PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
             ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
PCD_DATA = ("ascii", "binary", "binary_compressed")
ROTATION_TOLERANCE = 1e-2


class PointCloudIOError(InputError):
    """A point-cloud or transform file is missing, malformed or of an unsupported type."""


def read_points(path: str | Path) -> np.ndarray:
    """Read a point cloud file into a ``[N, 3]`` float32 array (metres, the file's own frame).

    ``.ply`` / ``.pcd`` are read here (header checked whole, point count against the header; rare
    layouts, PLY with list properties or vertices after another element and compressed PCD, through
    Open3D with the count checked); ``.npy`` must hold an ``N x C`` numeric array with
    ``C >= 3`` (the first three columns are x, y, z); ``.bin`` is a KITTI velodyne scan
    (float32 x, y, z, reflectance).
    """
    path = _existing_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _xyz_columns(_load_npy(path), path)
    if suffix == ".bin":
        return _read_kitti_bin(path)
    if suffix == ".ply":
        return _read_ply(path)
    if suffix == ".pcd":
        return _read_pcd(path)
    raise PointCloudIOError(f"{path}: unsupported point-cloud type {suffix!r}; expected one of {POINT_CLOUD_SUFFIXES}")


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
    return np.ascontiguousarray(array[:, :3], dtype=np.float32)


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise PointCloudIOError(f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each)")
    return _xyz_columns(np.fromfile(path, dtype=np.float32).reshape(-1, 4), path)


def _read_open3d(path: Path, expected: int | None) -> np.ndarray:
    """Points read by Open3D, refused unless they are the ``expected`` count of the file's header
    (Open3D reports a failed or short read only on its log and pads with zeros)."""
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points)
    if len(points) == 0:
        raise PointCloudIOError(f"{path}: no points could be read (empty or malformed {path.suffix} file)")
    if expected is not None and len(points) != expected:
        raise PointCloudIOError(f"{path}: its header gives {expected} points, {len(points)} could be read")
    return points.astype(np.float32)


def _header_lines(path: Path, end: bytes) -> tuple[list[str], int]:
    """The text lines of a file's header up to the line starting with ``end`` and the header's size in bytes."""
    with path.open("rb") as handle:
        head = handle.read(HEADER_LIMIT)
    lines, offset = [], 0
    for raw in head.splitlines(keepends=True):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if line.startswith(end.decode()):
            return lines, offset
    raise PointCloudIOError(f"{path}: no {end.decode()!r} line in the first {HEADER_LIMIT} bytes: not a valid header")


def _read_ply(path: Path) -> np.ndarray:
    """A PLY's vertices x, y, z, read here when the vertex element comes first with scalar properties
    (every count checked against the header: a cut file, a short line or a word that is not a
    number is refused; inf / nan are read as such); other layouts through Open3D with the count checked."""
    lines, header_size = _header_lines(path, b"end_header")
    if not lines or lines[0] != "ply":
        raise PointCloudIOError(f"{path}: not a PLY file (no 'ply' first line)")
    fmt = next((line.split()[1] for line in lines if line.startswith("format ")), "")
    elements = [line.split() for line in lines if line.startswith("element ")]
    properties = []
    for line in lines[next((i for i, l in enumerate(lines) if l.startswith("element vertex")), len(lines)) + 1:]:
        if not line.startswith("property "):
            break
        properties.append(line.split()[1:])
    if not elements or elements[0][:2] != ["element", "vertex"] or len(elements[0]) != 3:
        return _read_open3d(path, None)
    count = int(elements[0][2]) if elements[0][2].isdigit() else -1
    if count <= 0:
        raise PointCloudIOError(f"{path}: no points (its header gives {elements[0][2]!r} vertices)")
    names = [words[-1] for words in properties]
    if any(words[0] == "list" or words[0] not in PLY_TYPES for words in properties) or not {"x", "y", "z"} <= set(names):
        return _read_open3d(path, count)
    columns = [names.index(axis) for axis in "xyz"]
    if fmt == "ascii":
        return _ascii_points(path, header_size, count, len(names), columns)
    if fmt not in PLY_ENDIAN:
        raise PointCloudIOError(f"{path}: unknown PLY format {fmt!r}")
    dtype = np.dtype([(f"f{index}", PLY_ENDIAN[fmt] + PLY_TYPES[words[0]]) for index, words in enumerate(properties)])
    vertices = _binary_records(path, header_size, count, dtype)
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf, refused later as non-finite
        return np.stack([vertices[f"f{column}"] for column in columns], axis=1).astype(np.float32)


def _binary_records(path: Path, header_size: int, count: int, dtype: np.dtype) -> np.ndarray:
    """``count`` records of ``dtype`` after the header; PointCloudIOError when the file holds fewer."""
    available = path.stat().st_size - header_size
    if available < count * dtype.itemsize:
        raise PointCloudIOError(
            f"{path}: cut short: its header gives {count} points ({count * dtype.itemsize} bytes), "
            f"the file holds {available} bytes of them ({available // dtype.itemsize} whole points)")
    return np.fromfile(path, dtype=dtype, count=count, offset=header_size)


def _ascii_points(path: Path, header_size: int, count: int, width: int, columns: list[int]) -> np.ndarray:
    """x, y, z (at ``columns``) of the first ``count`` text lines after the header, each of ``width`` numbers."""
    with path.open("rb") as handle:
        handle.seek(header_size)
        rows = [line.split() for line in handle.read().decode("ascii", errors="replace").splitlines() if line.strip()]
    if len(rows) < count:
        raise PointCloudIOError(f"{path}: cut short: its header gives {count} points, the file holds {len(rows)} lines")
    points = np.empty((count, 3), dtype=np.float64)
    for index, row in enumerate(rows[:count]):
        try:
            if len(row) < width:
                raise ValueError(f"{len(row)} values, {width} properties")
            points[index] = [float(row[column]) for column in columns]
        except ValueError as error:
            raise PointCloudIOError(f"{path}: point {index} is not {width} numbers ({error})") from None
    with np.errstate(over="ignore"):
        return points.astype(np.float32)


def _read_pcd(path: Path) -> np.ndarray:
    """A PCD's x, y, z: its header checked whole (Open3D can crash on a malformed one), ``ascii`` and
    ``binary`` data read here with the point count checked, ``binary_compressed`` through Open3D."""
    lines, header_size = _header_lines(path, b"DATA")
    fields = {line.split()[0]: line.split()[1:] for line in lines if line.split() and not line.startswith("#")}
    try:
        names, types = fields["FIELDS"], fields["TYPE"]
        sizes = [int(size) for size in fields["SIZE"]]
        counts = [int(count) for count in fields.get("COUNT", ["1"] * len(names))]
        count, data = int(fields["POINTS"][0]), fields["DATA"][0]
    except (KeyError, IndexError, ValueError) as error:
        raise PointCloudIOError(f"{path}: malformed PCD header ({type(error).__name__}: {error})") from None
    codes = [PCD_TYPES.get((kind, size)) for kind, size in zip(types, sizes)]
    if (not len(names) == len(types) == len(sizes) == len(counts) or None in codes or min(counts, default=0) < 1
            or not {"x", "y", "z"} <= set(names) or data not in PCD_DATA):
        raise PointCloudIOError(f"{path}: malformed PCD header (FIELDS {names}, SIZE {sizes}, TYPE {types}, "
                                f"COUNT {counts}, DATA {data!r})")
    if count <= 0:
        raise PointCloudIOError(f"{path}: no points (its header gives {count})")
    if data == "binary_compressed":
        return _read_open3d(path, count)
    columns = [sum(counts[: names.index(axis)]) for axis in "xyz"]
    if data == "ascii":
        return _ascii_points(path, header_size, count, sum(counts), columns)
    dtype = np.dtype([(f"f{index}", "<" + code, (n,)) for index, (code, n) in enumerate(zip(codes, counts))])
    vertices = _binary_records(path, header_size, count, dtype)
    flat = [np.asarray(vertices[f"f{names.index(axis)}"][:, 0], dtype=np.float64) for axis in "xyz"]
    with np.errstate(over="ignore"):
        return np.stack(flat, axis=1).astype(np.float32)
