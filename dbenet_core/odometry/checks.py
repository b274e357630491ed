"""Keyframe checks: each new map keyframe is registered by the learned registration against the
newest global keyframe, in line (offline, deterministic) or on a worker thread (the node, where
tracking never waits). A check returns its outcome; the coordinator applies it. A correction
never moves a pose along a direction that the check's own inliers do not constrain (their
point-to-plane information, :mod:`dbenet_core.degeneracy`): a ground-only match must not slide
the pose along the ground.

Frames: poses T_s0_sk in the segment's odometry frame; seconds.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dbenet_core.config import RegistrationConfig
from dbenet_core.degeneracy import Degeneracy, find_degeneracy, point_to_plane_information, remap
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import invert_transform, motion_magnitude, within
from dbenet_core.odometry.keyframes import GlobalKeyframe
from dbenet_core.pointcloud import voxel_downsample
from dbenet_core.registration import RegistrationResult, register_features
from dbenet_core.tracking import Keyframe


class _Synchronous:
    """Runs a submitted job at once (offline: checks are synchronous and deterministic)."""

    def submit(self, job, *args) -> Future:
        future: Future = Future()
        future.set_result(job(*args))
        return future

    def shutdown(self, wait: bool = True) -> None:
        """Nothing to stop."""


def check_runner(asynchronous: bool, name: str) -> ThreadPoolExecutor | _Synchronous:
    """Where checks run: one worker thread named ``name`` (``asynchronous``), else in line."""
    return ThreadPoolExecutor(1, thread_name_prefix=name) if asynchronous else _Synchronous()


@dataclass
class _Check:
    """A check in flight: the keyframe checked against, the new keyframe's tracked pose, its map
    keyframe and stamp (s), and the future of (features, result)."""

    reference: GlobalKeyframe
    pose: np.ndarray
    keyframe: Keyframe
    stamp: float | None
    future: Future


@dataclass
class CheckOutcome:
    """A finished check: the new global ``keyframe`` (at the corrected pose when corrected), the
    map keyframe it was tracked as, the ``correction`` (left, T_s0_s0' ; None when the check
    agreed or was rejected) and its one-line ``text``."""

    keyframe: GlobalKeyframe
    map_keyframe: Keyframe
    correction: np.ndarray | None
    text: str


class KeyframeChecks:
    """At most one check in flight (``skipped`` counts the keyframes not checked meanwhile); a
    global estimate that differs from the tracker by more than ``tolerance`` (m, deg) corrects it."""

    def __init__(self, config: RegistrationConfig, tolerance: tuple[float, float], min_information_share: float,
                 asynchronous: bool) -> None:
        self.config, self.tolerance, self.min_information_share = config, tolerance, min_information_share
        self._runner = check_runner(asynchronous, "odometry-check")
        self._check: _Check | None = None
        self.skipped = 0

    def reset(self) -> None:
        """Forget a check in flight (a new segment)."""
        self._check = None

    def close(self) -> None:
        """Stop the worker (waits for a check in flight)."""
        self._runner.shutdown(wait=True)

    def beyond_tolerance(self, difference: np.ndarray) -> bool:
        """Whether two estimates differing by ``difference`` (4x4) disagree beyond the tolerance."""
        return not within(difference, self.tolerance)

    def submit(self, prepared: np.ndarray, keyframe: Keyframe, reference: GlobalKeyframe, pose: np.ndarray,
               stamp_s: float | None) -> None:
        """Check the map ``keyframe`` tracked at ``pose`` (its ``prepared`` points, sensor frame)
        against ``reference`` (skipped while a check runs)."""
        if self._check is not None:
            self.skipped += 1
            return
        prior = invert_transform(reference.pose) @ pose
        future = self._runner.submit(_check_job, prepared.astype(np.float32), reference.features, self.config, prior,
                                     self.min_information_share)
        self._check = _Check(reference, pose.copy(), keyframe, stamp_s, future)

    def poll(self) -> CheckOutcome | None:
        """The outcome of a finished check (None while none has finished)."""
        check = self._check
        if check is None or not check.future.done():
            return None
        self._check = None
        features, result, degeneracy = check.future.result()
        pose, correction = check.pose, None
        if not result.accepted:
            text = f"check rejected ({result.reason}); tracking kept"
        else:
            corrected = check.reference.pose @ result.transformation
            if degeneracy.any:
                corrected = remap(pose, corrected, degeneracy)
            rotation_deg, translation = motion_magnitude(invert_transform(pose) @ corrected)
            agreement = f"{translation:.2f} m / {rotation_deg:.2f} deg"
            if self.beyond_tolerance(invert_transform(pose) @ corrected):
                correction, pose = corrected @ invert_transform(pose), corrected
                text = f"check disagreed by {agreement}, over the tolerance: pose corrected by the learned registration"
                if degeneracy.any:
                    text += f" (not along the directions its inliers leave unconstrained: {degeneracy.describe()})"
            else:
                text = f"check agreed within {agreement}"
        return CheckOutcome(GlobalKeyframe(pose.copy(), features, check.stamp), check.keyframe, correction, text)


def _check_job(points: np.ndarray, reference: Features, config: RegistrationConfig, prior: np.ndarray,
               min_information_share: float) -> tuple[Features, RegistrationResult, Degeneracy]:
    """Describe a keyframe ([N, 3] points, its sensor frame), register it globally against
    ``reference`` from the tracker's ``prior``, and find what its inliers leave unconstrained."""
    features = compute_features(points, config, "keyframe")
    result = register_features(features, reference, config, prior)
    source, _ = result.matched_points()
    inliers = source[result.inlier_mask] if result.accepted else np.zeros((0, 3))
    return features, result, find_degeneracy(_inlier_information(points, inliers, config.voxel.voxel_size), inliers,
                                             min_information_share)


def _inlier_information(points: np.ndarray, inliers: np.ndarray, voxel: float, neighbours: int = 20) -> np.ndarray:
    """Point-to-plane information (6x6, the keyframe's frame) of ``inliers`` [K, 3], with each
    normal fitted to the ``neighbours`` nearest of the keyframe's ``points`` downsampled to ``voxel`` m."""
    cloud = np.asarray(voxel_downsample(points, voxel).points)
    if len(inliers) == 0 or len(cloud) < 3:
        return np.zeros((6, 6))
    _, nearest = cKDTree(cloud).query(inliers, k=max(3, min(neighbours, len(cloud))))
    patches = cloud[nearest]
    patches = patches - patches.mean(axis=1, keepdims=True)
    _, _, axes = np.linalg.svd(patches, full_matrices=False)
    return point_to_plane_information(inliers, axes[:, -1, :])
