"""Global recovery: a scan registered by the learned registration against the last global
keyframes (newest first), without jump gates, refined by tracking from the estimate. Returns an
outcome; the caller moves the odometry.

Frames: poses T_s0_sk in the segment's odometry frame; covariances 6x6 (x, y, z, roll, pitch, yaw)
on the left in that frame; degrees.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import change_frame, invert_transform, make_transform, transform_points
from dbenet_core.odometry.keyframes import GlobalKeyframe
from dbenet_core.registration import RegistrationResult, register_features
from dbenet_core.tracking import Tracker, TrackResult


@dataclass
class Recovered:
    """A recovery's outcome: ``pose`` (T_s0_sk) and its ``covariance`` (odometry frame) when
    ``reason`` is None; the scan's ``features``, the last learned ``result`` (None: no keyframe) and
    tracking's refinement of it (its ``degeneracy`` says what the map leaves unconstrained there)."""

    pose: np.ndarray | None
    covariance: np.ndarray | None
    features: Features
    result: RegistrationResult | None
    reason: str | None
    refined: TrackResult | None = None


def disagreement(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """6x6 outer product of the difference between two poses T_odom_sensor, as a small motion on
    the left in odom (translation m, rotation vector rad): a covariance that covers it."""
    rotation = Rotation.from_matrix(second[:3, :3] @ first[:3, :3].T).as_rotvec()
    difference = np.concatenate([second[:3, 3] - first[:3, 3], rotation])
    return np.outer(difference, difference)


class Recovery:
    """The learned registration of ``config`` without jump gates; after a tracking failure also
    with the scan turned by each of ``yaws_deg`` about its z axis (learned descriptors are not
    invariant to large rotations). ``beyond_tolerance(T)`` says whether tracking's refinement moved
    the estimate enough to keep it (RANSAC without a guess can under-estimate the motion)."""

    def __init__(self, config: RegistrationConfig, yaws_deg: Iterable[float], tracker: Tracker,
                 beyond_tolerance: Callable[[np.ndarray], bool]) -> None:
        self.config = config.replace(gates=dataclasses.replace(
            config.gates, max_translation=float("inf"), max_rotation_deg=float("inf")))
        self.yaws_deg = tuple(yaws_deg)
        self.tracker, self.beyond_tolerance = tracker, beyond_tolerance

    def run(self, points: np.ndarray, prepared: np.ndarray, keyframes: Iterable[GlobalKeyframe],
            guess_pose: np.ndarray | None, turns: bool) -> Recovered:
        """Register ``points`` ([N, 3], sensor frame; ``prepared``: the tracker's points) against
        ``keyframes`` (newest last); ``guess_pose`` (T_s0_sk) is an extra ICP guess when a motion is
        known (after a kidnap it is wrong, and RANSAC needs none); ``turns``: also try the yaws."""
        features = compute_features(points, self.config, "scan")
        turned = {0.0: features}  # the scan turned by a yaw; the estimate is turned back below
        result = None
        for yaw in (0.0, *self.yaws_deg) if turns else (0.0,):
            turn = make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3))
            for reference in reversed(list(keyframes)):
                if yaw not in turned:
                    turned[yaw] = compute_features(transform_points(points, turn), self.config, "scan")
                guess = None if guess_pose is None else invert_transform(reference.pose) @ guess_pose @ \
                    invert_transform(turn)
                result = register_features(turned[yaw], reference.features, self.config, guess)
                if not result.accepted:
                    continue
                pose = reference.pose @ result.transformation @ turn
                covariance = change_frame(result.covariance, reference.pose)
                refined = self.tracker.track(prepared, pose, poor_guess=True)
                if refined.reason is None and self.beyond_tolerance(invert_transform(pose) @ refined.pose):
                    pose, covariance = refined.pose, refined.covariance
                elif refined.reason is None:  # two estimates: the covariance covers their difference
                    covariance = covariance + disagreement(pose, refined.pose)
                elif refined.reason is not None and yaw:  # a turned scan's estimate must pass the tracker's checks too (ground-only scans fool it)
                    continue
                return Recovered(pose, covariance, features, result, None, refined if refined.reason is None else None)
        failure = "no keyframe" if result is None else result.reason
        return Recovered(None, None, features, result, f"learned registration failed ({failure})")
