"""Overlapping submaps of a prior map around keyframes of its trajectory, and their description.

Why keyframes and not a grid: a submap centred on a pose the sensor really had, in that pose's
frame, looks like a scan taken there (the same range crop around the sensor, normals facing it,
the same tilt for a handheld sensor), which is what a scan to localise will be registered against;
and submaps lie only where the robot can be, so their number grows with the ground covered, never
with empty space (a grid cell over a field or a building's roof would be described for nothing).

Layout (:class:`SubmapLayout`): walking the trajectory in order, a pose becomes a keyframe when it
is at least ``spacing`` m from every keyframe chosen so far, so a route driven again adds none; a
submap holds the map's points within ``radius`` m of its keyframe (``radius`` > ``spacing`` / 2:
neighbouring submaps overlap, and every pose of the trajectory lies within ``spacing`` m of one).

Frames: a submap's ``pose`` is T_map_submap, its keyframe's sensor pose T_map_sensor; its points
and features are in the submap frame (metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.features import Features, compute_features
from dbenet_core.geometry import invert_transform, transform_points
from dbenet_core.localization.errors import MapError
from dbenet_core.localization.map_files import PriorMap


@dataclass(frozen=True)
class SubmapLayout:
    """Keyframes at least ``spacing`` m apart; each submap the map within ``radius`` m of its
    keyframe (metres; ``radius`` above half the spacing so that neighbours overlap)."""

    spacing: float = 10.0
    radius: float = 30.0

    def __post_init__(self) -> None:
        if not (self.spacing > 0 and self.radius > self.spacing / 2):
            raise MapError(f"submaps need spacing > 0 and radius > spacing / 2 (to overlap); got spacing "
                           f"{self.spacing} m, radius {self.radius} m")


@dataclass
class Submap:
    """Submap ``index`` of a map: ``pose`` T_map_submap (4x4, metres), ``radius`` (m), its keyframe's
    ``stamp_ns`` (None when the trajectory has no stamps), ``num_points`` (map points in it) and
    its ``features`` (keypoints in the submap frame, descriptors of ``config``)."""

    index: int
    pose: np.ndarray
    radius: float
    stamp_ns: int | None
    num_points: int
    features: Features

    @property
    def centre(self) -> np.ndarray:
        """The keyframe's position [3] (metres, map frame)."""
        return self.pose[:3, 3]

    def points(self, prior_map: PriorMap) -> np.ndarray:
        """The map's points in this submap, [N, 3] float64 in the submap frame."""
        return submap_points(prior_map, self.pose, self.radius)


def keyframe_indices(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of the keyframes among ``positions`` [T, 3] (metres): the first, then in order each
    position at least ``spacing`` m from every keyframe before it."""
    chosen: list[int] = []
    for index, position in enumerate(np.asarray(positions, dtype=np.float64)):
        if not chosen or np.linalg.norm(positions[chosen] - position, axis=1).min() >= spacing:
            chosen.append(index)
    return np.asarray(chosen, dtype=np.int64)


def submap_points(prior_map: PriorMap, pose: np.ndarray, radius: float) -> np.ndarray:
    """The map points within ``radius`` m of ``pose``'s position, moved into ``pose``'s frame
    (T_map_submap): [N, 3] float64, metres."""
    inside = prior_map.points[prior_map.near(pose[:3, 3], radius)]
    return transform_points(inside, invert_transform(pose))


def submap_keyframes(prior_map: PriorMap, layout: SubmapLayout) -> tuple[np.ndarray, list[int | None]]:
    """(T_map_submap [S, 4, 4], stamps_ns) of the layout's keyframes along the map's trajectory.
    MapError when the map has no trajectory (a map made elsewhere: only ``dbenet map`` writes one)."""
    trajectory = prior_map.trajectory
    if trajectory is None or len(trajectory) == 0:
        raise MapError(f"{prior_map.path}: no trajectory_tum.txt beside the map: submaps are centred on the "
                       "trajectory's keyframes (build the map with 'dbenet map')")
    chosen = keyframe_indices(trajectory.poses[:, :3, 3], layout.spacing)
    stamps = [None if trajectory.stamps_ns is None else int(trajectory.stamps_ns[i]) for i in chosen]
    return trajectory.poses[chosen], stamps


def describe_submap(prior_map: PriorMap, index: int, pose: np.ndarray, stamp_ns: int | None, radius: float,
                    config: RegistrationConfig) -> Submap:
    """Submap ``index`` at ``pose`` described by :func:`dbenet_core.features.compute_features`
    with ``config``. RegistrationError when it has too few points or keypoints to register against."""
    points = submap_points(prior_map, pose, radius)
    return Submap(index, pose, radius, stamp_ns, len(points), compute_features(points, config, f"submap {index}"))
