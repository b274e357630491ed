"""Training pairs for descriptor learning: the FCGF 3DMatch training layout and the KITTI odometry layout.

Both real and synthetic data (``dbenet_core.synthetic`` writes the same layouts) are served:

- 3DMatch training layout (FCGF / IMFNet): ``<root>/<name>.npz`` fragments whose ``pcd`` array is in a
  common (world) frame, plus pair lists ``<root>/<scene>-<thr>.txt`` with lines ``f0.npz f1.npz overlap``.
  The ground truth of every pair is the identity before augmentation.
- KITTI odometry layout: ``sequences/<seq>/velodyne/*.bin`` + poses; pairs are scans at least
  ``min_distance`` metres apart (FCGF: 10 m), ground truth from the poses (no ICP refinement here).

Every sample is a deterministic function of (seed, epoch, index), so training resumes bit for bit.
Augmentation per cloud: voxel subsampling at ``voxel_size`` (one input point per voxel), a crop of the
``crop_voxels`` voxels nearest to a random point of the overlap, and a random rotation about the cloud's
centroid: any axis and up to ``max_rotation_deg`` indoors (``rotation="so3"``), about the vertical z axis
outdoors (``rotation="z"``, plus a tilt of up to ``LIDAR_TILT_DEG``: LiDAR scans share gravity to a few degrees).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dbenet_core.datasets.kitti import KittiError, KittiSequence, read_velodyne_bin
from dbenet_core.errors import InputError
from dbenet_core.geometry import transform_points
from dbenet_core.sparse import quantize

RotationMode = Literal["so3", "z", "none"]
LIDAR_TILT_DEG = 5.0
"""Tilt (degrees, about a random horizontal axis) added to the yaw of LiDAR samples: a handheld or
vehicle-mounted sensor is level only to a few degrees (the real-data yardstick re-poses with a yaw)."""


class TrainingDataError(InputError):
    """A training data set is missing, malformed or yields no usable pair."""


@dataclass
class TrainingPair:
    """Two clouds and the ground truth ``T_1_0`` (4 x 4) mapping cloud-0 points into cloud 1's frame;
    ``viewpoint0`` / ``viewpoint1``: where each cloud's sensor is in its frame (metres; the origin of
    the raw cloud's frame, moved by the augmentation), which normals face (FPFH)."""

    points0: np.ndarray
    points1: np.ndarray
    T_1_0: np.ndarray
    name: str
    viewpoint0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    viewpoint1: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class AugmentConfig:
    """Sample preparation; ``voxel_size`` and ``overlap_radius`` in metres, ``None`` crop keeps all voxels."""

    voxel_size: float
    rotation: RotationMode = "so3"
    max_rotation_deg: float = 360.0
    max_tilt_deg: float = 0.0
    crop_voxels: int | None = 3000
    overlap_radius_factor: float = 1.5

    @classmethod
    def indoor(cls, voxel_size: float = 0.025, crop_voxels: int | None = 3000) -> "AugmentConfig":
        return cls(voxel_size=voxel_size, rotation="so3", crop_voxels=crop_voxels)

    @classmethod
    def outdoor(cls, voxel_size: float = 0.3, crop_voxels: int | None = 3000) -> "AugmentConfig":
        return cls(voxel_size=voxel_size, rotation="z", crop_voxels=crop_voxels, max_tilt_deg=LIDAR_TILT_DEG)


def _voxel_subsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One input point per occupied voxel (the one ``quantize`` reports first), float32."""
    _, _, first = quantize(np.asarray(points, dtype=np.float32), voxel_size)
    return points[np.sort(first.numpy())].astype(np.float32)


def _random_rotation(points: np.ndarray, mode: RotationMode, max_deg: float, rng: np.random.Generator,
                     max_tilt_deg: float = 0.0) -> np.ndarray:
    """4 x 4 rotation about the centroid of ``points``: random axis (so3) or z, angle in [0, max_deg),
    then (with ``max_tilt_deg`` > 0) a tilt in [0, max_tilt_deg) about a random horizontal axis."""
    T = np.eye(4)
    if mode == "none":
        return T
    axis = np.array([0.0, 0.0, 1.0]) if mode == "z" else rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0.0, max_deg))
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    if max_tilt_deg > 0.0:
        heading = rng.uniform(0.0, 2.0 * np.pi)
        tilt_axis = np.array([np.cos(heading), np.sin(heading), 0.0])
        R = Rotation.from_rotvec(tilt_axis * np.deg2rad(rng.uniform(0.0, max_tilt_deg))).as_matrix() @ R
    centroid = points.mean(axis=0)
    T[:3, :3] = R
    T[:3, 3] = centroid - R @ centroid
    return T


def _crop_to_overlap(points0: np.ndarray, points1: np.ndarray, T_1_0: np.ndarray, count: int, radius: float,
                     rng: np.random.Generator, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Keep the ``count`` points of each cloud nearest to a random overlapping point (in cloud 1's frame)."""
    moved0 = transform_points(points0, T_1_0)
    distance, _ = cKDTree(points1).query(moved0, k=1, distance_upper_bound=radius)
    overlapping = np.flatnonzero(np.isfinite(distance))
    if len(overlapping) == 0:
        raise TrainingDataError(f"pair {name}: the clouds do not overlap under the ground truth (radius {radius} m)")
    centre = moved0[rng.choice(overlapping)]
    keep0 = cKDTree(moved0).query(centre, k=min(count, len(points0)))[1]
    keep1 = cKDTree(points1).query(centre, k=min(count, len(points1)))[1]
    return points0[np.sort(np.atleast_1d(keep0))], points1[np.sort(np.atleast_1d(keep1))]


def prepare_pair(points0: np.ndarray, points1: np.ndarray, T_1_0: np.ndarray, augment: AugmentConfig,
                 rng: np.random.Generator, name: str) -> TrainingPair:
    """Crop and rotate a pair of voxel-subsampled clouds; the returned ``T_1_0`` accounts for the rotations."""
    if augment.crop_voxels is not None:
        points0, points1 = _crop_to_overlap(points0, points1, T_1_0, augment.crop_voxels,
                                            augment.overlap_radius_factor * augment.voxel_size, rng, name)
    R0 = _random_rotation(points0, augment.rotation, augment.max_rotation_deg, rng, augment.max_tilt_deg)
    R1 = _random_rotation(points1, augment.rotation, augment.max_rotation_deg, rng, augment.max_tilt_deg)
    T = R1 @ T_1_0 @ np.linalg.inv(R0)
    return TrainingPair(transform_points(points0, R0), transform_points(points1, R1), T, name, R0[:3, 3].copy(), R1[:3, 3].copy())


def positive_pairs(points0: np.ndarray, points1: np.ndarray, T_1_0: np.ndarray, radius: float) -> np.ndarray:
    """All index pairs (i, j) with ``|T_1_0 p0_i - p1_j| < radius`` (metres), int64 [P, 2]."""
    neighbours = cKDTree(points1).query_ball_point(transform_points(points0, T_1_0), r=radius)
    counts = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
    if counts.sum() == 0:
        return np.zeros((0, 2), dtype=np.int64)
    rows = np.repeat(np.arange(len(points0), dtype=np.int64), counts)
    cols = np.concatenate([np.asarray(n, dtype=np.int64) for n in neighbours if n])
    return np.stack([rows, cols], axis=1)


@dataclass
class PairRecord:
    """One raw pair: two loaders of [N, 3] metres and the raw ground truth ``T_1_0``."""

    name: str
    source0: Path
    source1: Path
    T_1_0: np.ndarray


class PairDataset:
    """Deterministic augmented pairs over a list of :class:`PairRecord` (indexable, ``len``)."""

    def __init__(self, records: Sequence[PairRecord], augment: AugmentConfig, load, seed: int = 0,
                 cache_clouds: int = 512):
        if len(records) == 0:
            raise TrainingDataError("the data set has no pairs")
        self.records = list(records)
        self.augment = augment
        self.seed = int(seed)
        self._load = load
        self._cache: dict[Path, np.ndarray] = {}
        self._cache_clouds = cache_clouds

    def _cloud(self, path: Path) -> np.ndarray:
        """The voxel-subsampled cloud of ``path`` (kept for the next epochs up to ``cache_clouds`` clouds)."""
        cloud = self._cache.get(path)
        if cloud is None:
            cloud = _voxel_subsample(self._load(path), self.augment.voxel_size)
            if len(self._cache) < self._cache_clouds:
                self._cache[path] = cloud
        return cloud

    def __len__(self) -> int:
        return len(self.records)

    def sample(self, index: int, epoch: int = 0) -> TrainingPair:
        """The augmented pair ``index`` of ``epoch``; the same arguments always give the same pair."""
        record = self.records[index]
        rng = np.random.default_rng([self.seed, epoch, index])
        return prepare_pair(self._cloud(record.source0), self._cloud(record.source1), record.T_1_0,
                            self.augment, rng, record.name)

    def __getitem__(self, index: int) -> TrainingPair:
        return self.sample(index, 0)


def load_npz_points(path: Path) -> np.ndarray:
    """The ``pcd`` points ``[N, 3]`` float32 of an FCGF 3DMatch training fragment (metres, world frame)."""
    try:
        with np.load(path) as data:
            points = np.asarray(data["pcd"], dtype=np.float32)
    except (OSError, KeyError, ValueError) as error:
        raise TrainingDataError(f"cannot read fragment {path}: {error}") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise TrainingDataError(f"fragment {path}: 'pcd' must be a non-empty [N, 3] array, got {points.shape}")
    return points


def threedmatch_records(root: Path, overlap_threshold: float = 0.30) -> list[PairRecord]:
    """Pairs of the FCGF 3DMatch training layout under ``root`` from the ``*-<thr>.txt`` lists."""
    root = Path(root)
    lists = sorted(root.glob(f"*-{overlap_threshold:.2f}.txt"))
    if not lists:
        raise TrainingDataError(f"no pair lists '*-{overlap_threshold:.2f}.txt' under {root}")
    records = []
    for pair_list in lists:
        for line_number, line in enumerate(pair_list.read_text().splitlines(), start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) < 2:
                raise TrainingDataError(f"{pair_list}:{line_number}: expected 'f0.npz f1.npz overlap', got {line!r}")
            source0, source1 = root / fields[0], root / fields[1]
            for source in (source0, source1):
                if not source.is_file():
                    raise TrainingDataError(f"{pair_list}:{line_number}: fragment {source} does not exist")
            records.append(PairRecord(f"{Path(fields[0]).stem}/{Path(fields[1]).stem}", source0, source1, np.eye(4)))
    if not records:
        raise TrainingDataError(f"the pair lists under {root} are empty")
    return records


def threedmatch_dataset(root: Path, augment: AugmentConfig, seed: int = 0,
                        overlap_threshold: float = 0.30) -> PairDataset:
    """3DMatch-layout training pairs (real or synthetic) with augmentation."""
    return PairDataset(threedmatch_records(root, overlap_threshold), augment, load_npz_points, seed)


def load_scan_points(path: Path) -> np.ndarray:
    """The ``[N, 3]`` points of a KITTI ``.bin`` scan (metres, sensor frame)."""
    return read_velodyne_bin(path)[:, :3]


def kitti_records(root: Path, sequences: Sequence[str] | None = None, min_distance: float = 10.0) -> list[PairRecord]:
    """Scan pairs of the KITTI odometry layout: every scan i with the first later scan j at least
    ``min_distance`` metres away (FCGF uses 10 m); ground truth ``T_j_i`` from the poses."""
    root = Path(root)
    if sequences is None:
        sequences = sorted(path.name for path in (root / "sequences").glob("*") if path.is_dir())
    if not sequences:
        raise TrainingDataError(f"no KITTI sequences under {root / 'sequences'}")
    records = []
    for name in sequences:
        try:
            sequence = KittiSequence.load(root, name)
        except KittiError as error:
            raise TrainingDataError(str(error)) from None
        poses = sequence.poses_velo
        if poses is None:
            raise TrainingDataError(f"KITTI sequence {name} under {root} has no poses: training needs ground truth")
        positions = poses[:, :3, 3]
        for i in range(len(sequence)):
            far = np.flatnonzero(np.linalg.norm(positions[i + 1:] - positions[i], axis=1) >= min_distance)
            if len(far) == 0:
                break
            j = i + 1 + int(far[0])
            records.append(PairRecord(f"{name}/{i:06d}-{j:06d}", sequence.scan_paths[i], sequence.scan_paths[j],
                                      np.linalg.inv(poses[j]) @ poses[i]))
    if not records:
        raise TrainingDataError(f"no KITTI scan pair under {root} is at least {min_distance} m apart")
    return records


def kitti_dataset(root: Path, augment: AugmentConfig, seed: int = 0, min_distance: float = 10.0,
                  sequences: Sequence[str] | None = None) -> PairDataset:
    """KITTI-layout training pairs (real or synthetic drives) with augmentation."""
    return PairDataset(kitti_records(root, sequences, min_distance), augment, load_scan_points, seed)
