"""Tracking: the fast half of sequential odometry. One scan is registered by GICP (small_gicp)
against a local map of recent keyframes, from the constant-velocity prior, with KISS-ICP's
adaptive correspondence threshold and deskewing by per-point times; health checks say when the
estimate cannot be trusted (then :class:`dbenet_core.odometry.Odometry` registers globally).
Along directions the geometry does not constrain (:mod:`dbenet_core.degeneracy`) the estimate
keeps the prior's motion. Jumps from the prior are judged by the odometry, which knows the motion.

Frames: poses are ``T_odom_sensor``; the map's points are in ``odom``; metres, seconds, degrees.
Why small_gicp GICP and these voxel sizes: docs/BENCHMARKS.md "Tracking ICP".
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import small_gicp
from scipy.spatial.transform import Rotation

from dbenet_core.config import OdometryConfig
from dbenet_core.degeneracy import Degeneracy, find_degeneracy, remap
from dbenet_core.estimation import covariance_from_information
from dbenet_core.geometry import change_frame, invert_transform, motion_magnitude, project_se3, transform_points
from dbenet_core.pointcloud import crop_range

# small_gicp's information matrix is over (rotation, translation) of a perturbation on the right
# (in the source frame); the package's covariances are (x, y, z, roll, pitch, yaw) on the left.
TRANSLATION_FIRST = np.r_[3:6, 0:3]
# With a poor guess (a second seed, after a gap) the first ICP pass reaches this many tracking voxels.
POOR_GUESS_REACH = 10.0
# A last ICP pass at this many tracking voxels, when the first reached further: far correspondences
# (no robust kernel) bias a converged estimate by decimetres.
FINE_REACH = 2.0
# The adaptive threshold measures a rotation error as its arc at the maximum range (KISS-ICP);
# with an unbounded range (the indoor preset) the arc is taken at this range (m).
MAX_ARC_RANGE = 100.0


def deskew(points: np.ndarray, times: np.ndarray, scan_motion: np.ndarray) -> np.ndarray:
    """``[N, 3]`` points (metres, sensor frame) taken at per-point ``times`` (seconds, any origin)
    moved to where the sensor was at mid-scan, assuming ``scan_motion`` (T_start_end, the motion
    over the whole scan) at a constant velocity, as KISS-ICP's deskewing does."""
    span = float(np.ptp(times)) if len(times) else 0.0
    if span <= 0.0:
        return points
    fraction = (times - times.min()) / span - 0.5
    rotation_vector = Rotation.from_matrix(scan_motion[:3, :3]).as_rotvec()
    rotations = Rotation.from_rotvec(fraction[:, None] * rotation_vector[None, :])
    return (rotations.apply(points) + fraction[:, None] * scan_motion[:3, 3][None, :]).astype(points.dtype)


class AdaptiveThreshold:
    """KISS-ICP's adaptive threshold: sigma (metres) of the prior's error, measured as the
    translation plus the arc at ``max_range`` of the rotation of ``prior^-1 estimate``, over the
    motions larger than ``min_motion``; ``initial`` until one was seen."""

    def __init__(self, initial: float, min_motion: float, max_range: float) -> None:
        self.initial, self.min_motion, self.max_range = initial, min_motion, max_range
        self._sum_squares, self._count = 0.0, 0

    def update(self, deviation: np.ndarray) -> None:
        """Add one model deviation ``prior^-1 @ estimate`` (4x4)."""
        rotation_deg, translation = motion_magnitude(deviation)
        error = translation + 2.0 * self.max_range * np.sin(np.radians(rotation_deg) / 2.0)
        if error > self.min_motion:
            self._sum_squares += error**2
            self._count += 1

    @property
    def sigma(self) -> float:
        return self.initial if self._count == 0 else float(np.sqrt(self._sum_squares / self._count))


@dataclass
class Keyframe:
    """A keyframe of the local map: its pose ``T_odom_sensor`` and points ``[N, 3]`` (sensor frame)."""

    pose: np.ndarray
    points: np.ndarray


class LocalMap:
    """The last ``size`` keyframes, downsampled to ``voxel`` m in odom, with small_gicp's
    covariances and k-d tree (rebuilt when a keyframe is added or the poses are corrected)."""

    def __init__(self, size: int, voxel: float, threads: int) -> None:
        self.keyframes: deque[Keyframe] = deque(maxlen=size)
        self.voxel, self.threads = voxel, threads
        self._target: tuple[small_gicp.PointCloud, small_gicp.KdTree] | None = None

    def add(self, pose: np.ndarray, points: np.ndarray) -> Keyframe:
        """Add (and return) a keyframe at ``pose`` (T_odom_sensor) with its ``[N, 3]`` points (sensor frame)."""
        downsampled = small_gicp.voxelgrid_sampling(np.asarray(points, dtype=np.float64), self.voxel, self.threads)
        keyframe = Keyframe(np.array(pose, dtype=np.float64), downsampled.points()[:, :3].copy())
        self.keyframes.append(keyframe)
        self._target = None
        return keyframe

    def correct(self, correction: np.ndarray, since: Keyframe) -> None:
        """Left-multiply the poses of ``since`` and the keyframes after it by ``correction``
        (all of them when ``since`` has left the map)."""
        keyframes = list(self.keyframes)
        first = next((index for index, keyframe in enumerate(keyframes) if keyframe is since), 0)
        for keyframe in keyframes[first:]:
            keyframe.pose = project_se3(correction @ keyframe.pose)
        self._target = None

    def target(self) -> tuple[small_gicp.PointCloud, small_gicp.KdTree]:
        """The map as a small_gicp target (points in odom, covariances, k-d tree)."""
        if self._target is None:
            points = np.concatenate([transform_points(k.points, k.pose) for k in self.keyframes])
            self._target = small_gicp.preprocess_points(points, downsampling_resolution=self.voxel,
                                                        num_threads=self.threads)
        return self._target

    def __len__(self) -> int:
        return len(self.keyframes)


@dataclass
class TrackResult:
    """A tracked scan: ``pose`` (T_odom_sensor), ``reason`` None when every health check passed,
    fitness (fraction of the scan's downsampled points with a map point within ``tracking_voxel``)
    and the RMSE of those distances (m), ``local_covariance`` (6x6, x y z roll pitch yaw of a small
    motion on the right of the pose, in the sensor frame), the correspondence distance used (m), the
    points after deskewing (sensor frame), ICP iterations and the directions the map did not
    constrain (``degeneracy``, sensor frame; the pose keeps the prior's motion along them)."""

    pose: np.ndarray
    reason: str | None
    fitness: float
    inlier_rmse: float
    num_inliers: int
    num_points: int
    local_covariance: np.ndarray
    distance: float
    points: np.ndarray
    iterations: int
    degeneracy: Degeneracy

    @property
    def covariance(self) -> np.ndarray:
        """The covariance in odom, of a small motion applied on the left of the pose."""
        return change_frame(self.local_covariance, self.pose)


class Tracker:
    """Scan-to-map GICP with an adaptive threshold and health checks (:class:`OdometryConfig`)."""

    def __init__(self, config: OdometryConfig, min_range: float, max_range: float) -> None:
        self.config, self.min_range, self.max_range = config, min_range, max_range
        self.reset()

    def reset(self) -> None:
        """Forget the map and the threshold's history."""
        config = self.config
        self.map = LocalMap(config.map_keyframes, config.tracking_voxel / 2.0, config.threads)
        self.threshold = AdaptiveThreshold(config.initial_threshold, config.min_motion, min(self.max_range, MAX_ARC_RANGE))

    def prepare(self, points: np.ndarray, times: np.ndarray | None, scan_motion: np.ndarray) -> np.ndarray:
        """Range-cropped ``[N, 3]`` float64 points, deskewed when per-point ``times`` (s) are given."""
        points = np.asarray(points, dtype=np.float64)
        if times is not None and len(times) == len(points):
            points = deskew(points, np.asarray(times, dtype=np.float64), scan_motion)
        return crop_range(points, self.min_range, self.max_range)

    def track(self, points: np.ndarray, seed_pose: np.ndarray, prior_pose: np.ndarray | None = None,
              poor_guess: bool = False) -> TrackResult:
        """Register prepared ``[N, 3]`` points (sensor frame) to the map from ``seed_pose``
        (T_odom_sensor) and run the health checks; along the directions the map does not constrain
        the pose keeps ``prior_pose`` (default: the seed). The first pass reaches 3 sigma of the
        adaptive threshold (``poor_guess``: at least ``POOR_GUESS_REACH`` voxels), a second at
        ``FINE_REACH`` voxels refines it. The map must hold a keyframe."""
        config = self.config
        prior_pose = seed_pose if prior_pose is None else prior_pose
        source = small_gicp.voxelgrid_sampling(points, config.tracking_voxel, config.threads)
        small_gicp.estimate_covariances(source, num_neighbors=10, num_threads=config.threads)
        target, tree = self.map.target()
        distance = 3.0 * self.threshold.sigma
        result = None
        fine = FINE_REACH * config.tracking_voxel
        reach = max(distance, POOR_GUESS_REACH * config.tracking_voxel) if poor_guess else distance
        for guess_distance in (reach, fine) if reach > fine else (reach,):
            result = small_gicp.align(target, source, tree, init_T_target_source=seed_pose if result is None
                                      else result.T_target_source, registration_type="GICP",
                                      max_correspondence_distance=guess_distance, num_threads=config.threads,
                                      max_iterations=config.icp_iterations)
        source_points = source.points()[:, :3]
        information = np.asarray(result.H)[np.ix_(TRANSLATION_FIRST, TRANSLATION_FIRST)]
        degeneracy = find_degeneracy(information, source_points, config.min_information_share)
        pose = np.asarray(result.T_target_source)
        if np.isfinite(pose).all():
            pose = project_se3(remap(prior_pose, pose, degeneracy) if degeneracy.any else pose)
        _, squared = tree.batch_nearest_neighbor_search(transform_points(source_points, pose), config.threads)
        squared = np.asarray(squared)
        inliers = squared <= config.tracking_voxel**2
        num_inliers = int(inliers.sum())
        fitness = num_inliers / max(len(source_points), 1)
        rmse = float(np.sqrt(squared[inliers].mean())) if num_inliers else float("inf")
        reason = self._health(pose, fitness, rmse, degeneracy)
        local = covariance_from_information(information, np.sqrt(2.0 * float(result.error) / max(3 * num_inliers - 6, 1)),
                                            num_inliers)
        return TrackResult(pose, reason, fitness, rmse, num_inliers, len(source_points), local, distance, points,
                           int(result.iterations), degeneracy)

    def accept(self, result: TrackResult, prior_pose: np.ndarray) -> None:
        """Let an accepted estimate update the adaptive threshold."""
        self.threshold.update(invert_transform(prior_pose) @ result.pose)

    def _health(self, pose: np.ndarray, fitness: float, rmse: float, degeneracy: Degeneracy) -> str | None:
        config = self.config
        if not np.isfinite(pose).all():
            return "tracking: the estimate holds NaN or infinite values"
        if fitness < config.min_fitness:
            return f"tracking fitness {fitness:.3f} < {config.min_fitness}"
        if rmse > config.max_rmse:
            return f"tracking inlier RMSE {rmse:.3f} m > {config.max_rmse} m"
        if len(degeneracy.translation) == 3 or len(degeneracy.rotation) == 3:
            return f"tracking degenerate in every direction of a block: {degeneracy.describe()}"
        return None
