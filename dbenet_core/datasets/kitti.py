"""The KITTI odometry layout: reading and writing scans, poses, calibration and times (no ROS).

Layout of a data set root::

    <root>/sequences/<seq>/velodyne/000000.bin ...   float32 x, y, z, reflectance (metres)
    <root>/sequences/<seq>/times.txt                 one time per scan, seconds from the sequence start
    <root>/sequences/<seq>/calib.txt                 "KEY: 12 values" rows (P0..P3, Tr), 3x4 row-major
    <root>/poses/<seq>.txt                           12 values per scan (ground truth, sequences 00-10)

KITTI ground-truth poses are poses of the left grey camera (cam0) in the cam0 frame of the first
scan: P_i = T_cam0(0)_cam0(i). ``Tr`` maps velodyne points into cam0 (T_cam0_velo), so the
velodyne pose in the velodyne frame of the first scan is ``inv(Tr) @ P_i @ Tr``
(:func:`velo_poses_from_camera`). All matrices are returned 4x4 homogeneous.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbenet_core.errors import InputError

VALUES_PER_POINT = 4
VALUES_PER_MATRIX = 12
SCAN_NAME_FORMAT = "{:06d}.bin"


class KittiError(InputError):
    """A KITTI file or folder that is missing or malformed; the message names the file and problem."""


def _homogeneous(rows12: np.ndarray) -> np.ndarray:
    matrices = np.tile(np.eye(4), (rows12.shape[0], 1, 1))
    matrices[:, :3, :] = rows12.reshape(-1, 3, 4)
    return matrices


def _matrix_rows(matrices: np.ndarray, what: str) -> np.ndarray:
    matrices = np.asarray(matrices, dtype=np.float64)
    if matrices.ndim == 2:
        matrices = matrices[None]
    if matrices.ndim != 3 or matrices.shape[1:] not in ((3, 4), (4, 4)):
        raise KittiError(f"{what} must be 3x4 or 4x4 matrices, got shape {matrices.shape}")
    if not np.isfinite(matrices).all():
        raise KittiError(f"{what} contain NaN or Inf")
    return matrices[:, :3, :].reshape(-1, VALUES_PER_MATRIX)


def _format_row(values: np.ndarray) -> str:
    return " ".join(f"{value:.17g}" for value in values)


def _read_text(path: Path | str) -> list[str]:
    path = Path(path)
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise KittiError(f"cannot read {path}: {err}") from err


def _parse_floats(text: str, path: Path | str, line_number: int, expected: int) -> np.ndarray:
    try:
        values = np.array([float(token) for token in text.split()], dtype=np.float64)
    except ValueError as err:
        raise KittiError(f"{path}:{line_number}: not a list of numbers: {text[:60]!r}") from err
    if values.size != expected:
        raise KittiError(f"{path}:{line_number}: expected {expected} values, found {values.size}")
    return values


def read_velodyne_bin(path: Path | str) -> np.ndarray:
    """[N,4] float32 x, y, z (metres, velodyne frame), reflectance of a KITTI .bin scan."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as err:
        raise KittiError(f"cannot read scan {path}: {err}") from err
    if raw.size % VALUES_PER_POINT:
        raise KittiError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 (float32 x, y, z, reflectance)")
    return raw.reshape(-1, VALUES_PER_POINT).astype(np.float32, copy=False)


def write_velodyne_bin(path: Path | str, points: np.ndarray) -> None:
    """Write [N,4] x, y, z (metres), reflectance as little-endian float32 (the KITTI .bin format)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != VALUES_PER_POINT:
        raise KittiError(f"scan must have shape [N, 4] (x, y, z, reflectance), has {points.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    points.astype("<f4").tofile(path)


def read_poses(path: Path | str) -> np.ndarray:
    """[T,4,4] poses of a KITTI pose file (12 values per line, row-major 3x4)."""
    lines = [(number, line) for number, line in enumerate(_read_text(path), start=1) if line.strip()]
    if not lines:
        raise KittiError(f"{path}: no poses")
    rows = np.stack([_parse_floats(line, path, number, VALUES_PER_MATRIX) for number, line in lines])
    return _homogeneous(rows)


def write_poses(path: Path | str, poses: np.ndarray) -> None:
    """Write [T,4,4] (or [T,3,4]) poses as KITTI pose lines (lossless decimal)."""
    rows = _matrix_rows(poses, "poses")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("".join(_format_row(row) + "\n" for row in rows))


def read_calib(path: Path | str) -> dict[str, np.ndarray]:
    """Calibration matrices of a KITTI calib.txt by key (P0..P3, Tr), each 4x4; ``Tr`` is T_cam0_velo."""
    calib = {}
    for number, line in enumerate(_read_text(path), start=1):
        if not line.strip():
            continue
        key, separator, values = line.partition(":")
        if not separator or not key.strip():
            raise KittiError(f"{path}:{number}: expected 'KEY: 12 values', found {line[:60]!r}")
        calib[key.strip()] = _homogeneous(_parse_floats(values, path, number, VALUES_PER_MATRIX)[None])[0]
    if "Tr" not in calib:
        raise KittiError(f"{path}: no 'Tr' (velodyne to cam0) entry; keys: {sorted(calib)}")
    return calib


def write_calib(path: Path | str, calib: Mapping[str, np.ndarray]) -> None:
    """Write calibration matrices (3x4 or 4x4 each, ``Tr`` required) as a KITTI calib.txt."""
    if "Tr" not in calib:
        raise KittiError(f"calibration needs a 'Tr' (velodyne to cam0) entry; keys: {sorted(calib)}")
    lines = [f"{key}: {_format_row(_matrix_rows(matrix, f'calib {key}')[0])}\n" for key, matrix in calib.items()]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("".join(lines))


def read_times(path: Path | str) -> np.ndarray:
    """[T] float64 scan times in seconds from the sequence start (times.txt)."""
    lines = [(number, line) for number, line in enumerate(_read_text(path), start=1) if line.strip()]
    times = np.array([_parse_floats(line, path, number, 1)[0] for number, line in lines], dtype=np.float64)
    if times.size == 0:
        raise KittiError(f"{path}: no times")
    if not np.isfinite(times).all() or np.any(np.diff(times) < 0):
        raise KittiError(f"{path}: times must be finite and non-decreasing")
    return times


def write_times(path: Path | str, times: np.ndarray) -> None:
    """Write [T] scan times (seconds) as a KITTI times.txt."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or not np.isfinite(times).all():
        raise KittiError(f"times must be a finite 1-D array, got shape {times.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("".join(f"{t:.17g}\n" for t in times))


def velo_poses_from_camera(poses_camera: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """[T,4,4] velodyne poses in the first scan's velodyne frame: inv(Tr) @ P_i @ Tr."""
    return np.linalg.inv(Tr) @ poses_camera @ Tr


def camera_poses_from_velo(poses_velo: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """[T,4,4] KITTI cam0 poses of velodyne poses: Tr @ pose_velo_i @ inv(Tr) (inverse of velo_poses_from_camera)."""
    return Tr @ poses_velo @ np.linalg.inv(Tr)


def standard_poses_path(sequence_dir: Path | str) -> Path:
    """Where the standard layout keeps a sequence's poses: <sequence_dir>/../../poses/<seq>.txt."""
    sequence_dir = Path(sequence_dir)
    return sequence_dir.parent.parent / "poses" / f"{sequence_dir.name}.txt"


@dataclass(frozen=True)
class KittiSequence:
    """One KITTI odometry sequence: scan files, times (s), calibration and camera-0 poses (or None).

    Build it with :meth:`load` (data set root and sequence name) or :meth:`from_dir`.
    """

    sequence_dir: Path
    scan_paths: tuple[Path, ...]
    times: np.ndarray
    calib: dict[str, np.ndarray]
    poses_camera: np.ndarray | None

    @classmethod
    def load(cls, root: Path | str, sequence: str, poses_path: Path | str | None = None) -> KittiSequence:
        """The sequence ``<root>/sequences/<sequence>`` with poses from ``<root>/poses/<sequence>.txt``."""
        return cls.from_dir(Path(root) / "sequences" / sequence, poses_path)

    @classmethod
    def from_dir(cls, sequence_dir: Path | str, poses_path: Path | str | None = None) -> KittiSequence:
        """A sequence folder (velodyne/, times.txt, calib.txt); poses from ``poses_path`` when given,
        else from the standard ../../poses/<seq>.txt when that exists, else none."""
        sequence_dir = Path(sequence_dir)
        velodyne_dir = sequence_dir / "velodyne"
        if not velodyne_dir.is_dir():
            raise KittiError(f"{sequence_dir} is not a KITTI sequence folder: no velodyne/ directory")
        scan_paths = tuple(sorted(velodyne_dir.glob("*.bin")))
        if not scan_paths:
            raise KittiError(f"{velodyne_dir}: no .bin scans")
        times = read_times(sequence_dir / "times.txt")
        if times.size != len(scan_paths):
            raise KittiError(f"{sequence_dir}: {len(scan_paths)} scans but {times.size} times in times.txt")
        calib = read_calib(sequence_dir / "calib.txt")
        if poses_path is None and standard_poses_path(sequence_dir).is_file():
            poses_path = standard_poses_path(sequence_dir)
        poses_camera = None if poses_path is None else read_poses(poses_path)
        if poses_camera is not None and len(poses_camera) != len(scan_paths):
            raise KittiError(f"{poses_path}: {len(poses_camera)} poses for {len(scan_paths)} scans")
        return cls(sequence_dir, scan_paths, times, calib, poses_camera)

    def __len__(self) -> int:
        return len(self.scan_paths)

    @property
    def Tr(self) -> np.ndarray:
        """4x4 T_cam0_velo: maps velodyne points into the cam0 frame."""
        return self.calib["Tr"]

    @property
    def poses_velo(self) -> np.ndarray | None:
        """[T,4,4] velodyne poses in the first scan's velodyne frame, or None without poses."""
        return None if self.poses_camera is None else velo_poses_from_camera(self.poses_camera, self.Tr)

    def _checked_index(self, index: int) -> int:
        if not -len(self) <= index < len(self):
            raise KittiError(f"scan index {index} out of range for {len(self)} scans in {self.sequence_dir}")
        return index % len(self)

    def scan(self, index: int) -> np.ndarray:
        """[N,4] float32 x, y, z (metres, velodyne frame), reflectance of scan ``index``."""
        return read_velodyne_bin(self.scan_paths[self._checked_index(index)])

    def pose_velo(self, index: int) -> np.ndarray | None:
        """4x4 pose of the velodyne at scan ``index`` in the first scan's velodyne frame, or None."""
        if self.poses_camera is None:
            return None
        return velo_poses_from_camera(self.poses_camera[self._checked_index(index)], self.Tr)


def write_sequence(
    root: Path | str,
    sequence: str,
    scans: Iterable[np.ndarray],
    times: np.ndarray,
    calib: Mapping[str, np.ndarray],
    poses_velo: np.ndarray | None = None,
) -> KittiSequence:
    """Write a sequence in the standard layout under ``root`` and return it loaded.

    ``scans`` are [N,4] float32 arrays, ``times`` seconds, ``calib`` needs ``Tr``; ``poses_velo``
    ([T,4,4] velodyne poses in the first scan's velodyne frame) are stored as KITTI camera-0 poses.
    """
    sequence_dir = Path(root) / "sequences" / sequence
    count = 0
    for count, scan in enumerate(scans, start=1):
        write_velodyne_bin(sequence_dir / "velodyne" / SCAN_NAME_FORMAT.format(count - 1), scan)
    if count != len(times):
        raise KittiError(f"{count} scans but {len(times)} times")
    write_times(sequence_dir / "times.txt", times)
    write_calib(sequence_dir / "calib.txt", calib)
    if poses_velo is not None:
        Tr = _homogeneous(_matrix_rows(calib["Tr"], "calib Tr"))[0]
        write_poses(standard_poses_path(sequence_dir), camera_poses_from_velo(np.asarray(poses_velo), Tr))
    return KittiSequence.load(root, sequence)
