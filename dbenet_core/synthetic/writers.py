"""Writers of generated data in the public layouts: KITTI odometry, 3DMatch training and test.

- KITTI odometry (via :mod:`dbenet_core.datasets.kitti`): ``<root>/sequences/<seq>/velodyne/*.bin``,
  ``times.txt``, ``calib.txt`` and ``<root>/poses/<seq>.txt`` (cam0 poses, KITTI's convention).
- 3DMatch training (FCGF / IMFNet): ``<root>/<scene>@seq-01_<idx:03d>.npz`` with ``pcd`` in the world
  frame and ``color``; pair lists ``<root>/<scene>-<thr:.2f>.txt`` with lines ``f0.npz f1.npz overlap``.
- 3DMatch test: ``<root>/fragments/<scene>/cloud_bin_<i>.ply`` in each fragment's own frame, and
  ``<root>/benchmarks/<benchmark>/<scene>/gt.log``, ``gt.info``, ``gt_overlap.log``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from dbenet_core.datasets import kitti
from dbenet_core.datasets.threedmatch import GroundTruthPair, write_ground_truth
from dbenet_core.estimation import point_to_point_information
from dbenet_core.geometry import invert_transform, transform_points
from dbenet_core.io import write_points
from dbenet_core.synthetic.drive import Drive
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.fragments import Fragment, overlap_ratio, voxel_average

OVERLAP_RADIUS = 0.0375  # metres: 1.5 x the 2.5 cm voxel of the 3DMatch protocol
BENCHMARK_OVERLAPS = {"3DMatch": (0.30, 1.0), "3DLoMatch": (0.10, 0.30)}

# A KITTI-like calibration with exact axes: velodyne (x forward, y left, z up) to cam0 (x right,
# y down, z forward), the camera 0.27 m ahead of and 0.08 m below the LiDAR; P0..P3 KITTI-like.
KITTI_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])
_FOCAL, _CX, _CY, _BASELINE = 718.856, 607.1928, 185.2157, 0.537


def kitti_calibration() -> dict[str, np.ndarray]:
    """Calibration written with synthetic drives: ``Tr`` (T_cam0_velo) and projections P0..P3 (3 x 4)."""
    calib = {}
    for index, offset in enumerate((0.0, -_BASELINE, 0.06, 0.06 - _BASELINE)):
        P = np.array([[_FOCAL, 0.0, _CX, _FOCAL * offset], [0.0, _FOCAL, _CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
        calib[f"P{index}"] = P
    calib["Tr"] = KITTI_TR[:3]
    return calib


def check_kitti_destination(root: Path | str, sequence: str) -> None:
    """Raise :class:`SyntheticError` when ``<root>/sequences/<sequence>/velodyne`` already holds files."""
    velodyne = Path(root) / "sequences" / sequence / "velodyne"
    if velodyne.is_dir() and any(velodyne.iterdir()):
        raise SyntheticError(f"{velodyne} already holds scans; write the sequence into an empty location")


def write_kitti_sequence(drive: Drive, root: Path | str, sequence: str = "00") -> kitti.KittiSequence:
    """Write ``drive`` as KITTI odometry sequence ``sequence`` under ``root``; returns it read back.
    Refuses (:class:`SyntheticError`) to add scans to a sequence folder that already has some.

    Poses are stored relative to the first scan (KITTI's convention): the velodyne pose of scan i
    in the first scan's velodyne frame is inv(T_world_sensor[0]) @ T_world_sensor[i].
    """
    if not drive.scans or len(drive.scans) != len(drive.poses) or len(drive.poses) != len(drive.times):
        raise SyntheticError(
            f"drive needs equally many scans, poses and times (>= 1), got {len(drive.scans)}, "
            f"{len(drive.poses)}, {len(drive.times)}"
        )
    check_kitti_destination(root, sequence)
    poses = np.asarray(drive.poses, dtype=np.float64)
    poses_velo = invert_transform(poses[0]) @ poses
    return kitti.write_sequence(root, sequence, drive.scans, np.asarray(drive.times), kitti_calibration(), poses_velo)


@dataclass
class FragmentPair:
    """Two fragments ``i`` < ``j`` of one scene, T_i_j (maps fragment j into fragment i), the
    overlap (the fraction of j's points within the overlap radius of i's points) and the 6 x 6
    information matrix of :func:`information_matrix`."""

    scene: str
    i: int
    j: int
    T_i_j: np.ndarray
    overlap: float
    information: np.ndarray


def _by_scene(fragments: Sequence[Fragment]) -> dict[str, list[Fragment]]:
    """Fragments grouped by scene, each group sorted by index; duplicates and bad names are errors."""
    if not fragments:
        raise SyntheticError("no fragments to write")
    scenes: dict[str, list[Fragment]] = {}
    for fragment in fragments:
        if not fragment.scene or "@" in fragment.scene or "/" in fragment.scene:
            raise SyntheticError(f"scene name {fragment.scene!r} must be non-empty without '@' or '/'")
        scenes.setdefault(fragment.scene, []).append(fragment)
    for scene, group in scenes.items():
        group.sort(key=lambda fragment: fragment.index)
        indices = [fragment.index for fragment in group]
        if len(set(indices)) != len(indices):
            raise SyntheticError(f"scene {scene!r} has repeated fragment indices {indices}")
    return scenes


def fragment_pairs(fragments: Sequence[Fragment], radius: float = OVERLAP_RADIUS,
                   min_overlap: float = 0.1) -> list[FragmentPair]:
    """All pairs of fragments of the same scene whose overlap (``radius`` metres) is at least
    ``min_overlap``; overlap and information are computed on copies voxelised at radius / 1.5."""
    pairs = []
    for scene, group in _by_scene(fragments).items():
        coarse = [voxel_average(fragment.points, radius / 1.5)[0] for fragment in group]
        for a in range(len(group)):
            for b in range(a + 1, len(group)):
                T_i_j = invert_transform(group[a].pose) @ group[b].pose
                overlap = overlap_ratio(coarse[a], coarse[b], T_i_j, radius)
                if overlap >= min_overlap:
                    information = information_matrix(coarse[a], coarse[b], T_i_j, radius)
                    pairs.append(FragmentPair(scene, group[a].index, group[b].index, T_i_j, overlap, information))
    return pairs


def information_matrix(points_i: np.ndarray, points_j: np.ndarray, T_i_j: np.ndarray, radius: float) -> np.ndarray:
    """6 x 6 information matrix of a pair, built like 3DMatch's gt.info.

    :func:`dbenet_core.estimation.point_to_point_information` of the points p of fragment i (its
    frame, metres) that have a point of j (mapped by ``T_i_j``) within ``radius``: sum of A^T A with
    A = [I | -[p]_x]; info[0, 0] is the number of these points. For an error vector e = (t, w),
    e^T info e / info[0, 0] is the mean of |t + w x p|^2.
    """
    moved = transform_points(np.asarray(points_j, dtype=np.float64), T_i_j)
    distances, _ = cKDTree(moved).query(points_i, distance_upper_bound=radius)
    return point_to_point_information(np.asarray(points_i, dtype=np.float64)[np.isfinite(distances)])


def write_threedmatch_train(fragments: Sequence[Fragment], root: Path | str, thresholds: Sequence[float] = (0.30, 0.10),
                            overlap_radius: float = OVERLAP_RADIUS) -> list[FragmentPair]:
    """Write the FCGF / IMFNet training layout under ``root``; returns the pairs listed at the lowest threshold.

    ``<scene>@seq-01_<idx:03d>.npz`` holds ``pcd`` [N, 3] float32 in the WORLD frame and ``color``
    [N, 3]; ``<scene>-<thr:.2f>.txt`` lists "f0.npz f1.npz overlap" for pairs with overlap >= thr.
    """
    scenes = _by_scene(fragments)
    if not thresholds or not all(0.0 <= threshold <= 1.0 for threshold in thresholds):
        raise SyntheticError(f"overlap thresholds must be a non-empty list of values in [0, 1], got {thresholds!r}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for fragment in fragments:
        colors = fragment.colors if fragment.colors is not None else np.zeros_like(fragment.points)
        np.savez(root / _train_name(fragment.scene, fragment.index),
                 pcd=transform_points(fragment.points, fragment.pose), color=colors.astype(np.float32))
    pairs = fragment_pairs(fragments, overlap_radius, min_overlap=min(thresholds))
    for scene in scenes:
        for threshold in thresholds:
            lines = [f"{_train_name(p.scene, p.i)} {_train_name(p.scene, p.j)} {p.overlap:.6f}\n"
                     for p in pairs if p.scene == scene and p.overlap >= threshold]
            (root / f"{scene}-{threshold:.2f}.txt").write_text("".join(lines))
    return pairs


def _train_name(scene: str, index: int) -> str:
    return f"{scene}@seq-01_{index:03d}.npz"


def write_threedmatch_test(fragments: Sequence[Fragment], root: Path | str, benchmark: str = "3DMatch",
                           overlap_radius: float = OVERLAP_RADIUS, allow_empty: bool = False) -> list[GroundTruthPair]:
    """Write the 3DMatch test layout under ``root``; returns the benchmark pairs written.

    ``fragments/<scene>/cloud_bin_<i>.ply`` in each fragment's own frame; for ``benchmark`` "3DMatch"
    the pairs with overlap > 0.30, for "3DLoMatch" those in (0.10, 0.30], written to
    ``benchmarks/<benchmark>/<scene>/gt.log`` (T_i_j maps j into i), ``gt.info`` and ``gt_overlap.log``.
    No pair in the benchmark's range is an error unless ``allow_empty`` (a set written scene by scene).
    """
    if benchmark not in BENCHMARK_OVERLAPS:
        raise SyntheticError(f"unknown benchmark {benchmark!r}; expected one of {sorted(BENCHMARK_OVERLAPS)}")
    low, high = BENCHMARK_OVERLAPS[benchmark]
    root = Path(root)
    scenes = _by_scene(fragments)
    for scene, group in scenes.items():
        for fragment in group:
            write_points(root / "fragments" / scene / f"cloud_bin_{fragment.index}.ply", fragment.points)
    selected = [p for p in fragment_pairs(fragments, overlap_radius, min_overlap=low) if low < p.overlap <= high]
    if not selected and not allow_empty:
        raise SyntheticError(f"no fragment pair has an overlap in ({low}, {high}] for benchmark {benchmark}")
    written = []
    for scene, group in scenes.items():
        scene_pairs = [p for p in selected if p.scene == scene]
        if not scene_pairs:
            continue
        num_fragments = group[-1].index + 1
        ground_truth = [GroundTruthPair(scene, p.i, p.j, num_fragments, p.T_i_j, p.information) for p in scene_pairs]
        folder = root / "benchmarks" / benchmark / scene
        write_ground_truth(folder, ground_truth)
        (folder / "gt_overlap.log").write_text("".join(f"{p.i},{p.j},{p.overlap:.4f}\n" for p in scene_pairs))
        written.extend(ground_truth)
    return written
