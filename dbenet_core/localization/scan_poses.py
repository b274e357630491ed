"""The pose of each scan of a map's bag, T_map_sensor (metres), from one of three sources.

- :class:`StampedPoses`: a stamped trajectory (a TUM file, a bag's pose topic) at the cloud's
  header stamp: the pose within :data:`POSE_TOLERANCE_NS` of it, else interpolated between poses
  at most :data:`MAX_POSE_GAP_NS` apart; the map frame is the trajectory's world frame.
- :class:`IndexedPoses`: a KITTI file, one pose per cloud of the topic in bag order.
- :class:`OdometryPoses`: the project's own odometry (:class:`dbenet_core.odometry.Odometry`), run
  scan by scan; the map frame is the first scan's sensor frame.

A source answers :meth:`pose` for each cloud in bag order: the pose, or None for a scan the
odometry could not place (the scan is left out of the map). Poses that do not cover a scan raise
:class:`~dbenet_core.localization.errors.MapError`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.localization.errors import MapError
from dbenet_core.odometry import Odometry
from dbenet_core.trajectory import Trajectory

POSE_TOLERANCE_NS = 1_000_000  # a pose this close to a cloud stamp is the cloud's pose
MAX_POSE_GAP_NS = 1_000_000_000  # poses farther apart than this are not interpolated between


class ScanPoses(Protocol):
    """Where each scan was: ``description`` says the source, ``world`` names the map frame ("" when
    the source does not name it), ``reinitialisations`` counts the odometry's restarts."""

    description: str
    world: str
    reinitialisations: int

    def pose(self, index: int, stamp_ns: int, frame_id: str, points: np.ndarray, times: np.ndarray | None
             ) -> np.ndarray | None:
        """T_map_sensor of cloud ``index`` (bag order) stamped ``stamp_ns``, or None to leave it out."""


class StampedPoses:
    """Poses of a stamped :class:`Trajectory` at the clouds' stamps."""

    reinitialisations = 0

    def __init__(self, trajectory: Trajectory) -> None:
        if trajectory.stamps_ns is None or len(trajectory) == 0:
            raise MapError(f"the {trajectory.source or 'trajectory'} has no stamped poses")
        self.trajectory = trajectory
        self.description = trajectory.source or "stamped poses"
        self.world = trajectory.world

    def pose(self, index: int, stamp_ns: int, frame_id: str, points: np.ndarray, times: np.ndarray | None
             ) -> np.ndarray:
        stamps = np.array([stamp_ns])
        if not self.trajectory.covers(stamps, POSE_TOLERANCE_NS, MAX_POSE_GAP_NS)[0]:
            first, last = self.trajectory.stamps_ns[0] * 1e-9, self.trajectory.stamps_ns[-1] * 1e-9
            raise MapError(f"the {self.description} has no pose at cloud {index} (stamp {stamp_ns * 1e-9:.3f} s): "
                           f"its {len(self.trajectory)} poses span {first:.3f}-{last:.3f} s and are interpolated "
                           f"across gaps of at most {MAX_POSE_GAP_NS * 1e-9:g} s")
        return self.trajectory.at(stamps, POSE_TOLERANCE_NS, MAX_POSE_GAP_NS)[0]


class IndexedPoses:
    """Poses of an unstamped trajectory (a KITTI file), one per cloud in bag order."""

    reinitialisations = 0
    world = ""

    def __init__(self, trajectory: Trajectory, clouds: int) -> None:
        if len(trajectory) < clouds:
            raise MapError(f"the {trajectory.source or 'trajectory'} has {len(trajectory)} poses for the bag's "
                           f"{clouds} clouds: a file without stamps needs one pose per cloud, in bag order")
        self.trajectory = trajectory
        self.description = trajectory.source or "poses, one per cloud"

    def pose(self, index: int, stamp_ns: int, frame_id: str, points: np.ndarray, times: np.ndarray | None
             ) -> np.ndarray:
        return self.trajectory.poses[index]


class OdometryPoses:
    """Poses of the project's odometry, stepped scan by scan with the keyframe checks in line (as
    ``replay`` runs it): the pose of an accepted or re-initialising step, None for a rejected or
    refused scan."""

    world = ""

    def __init__(self, config: RegistrationConfig, odometry: OdometryConfig | None = None) -> None:
        self.odometry = Odometry(config, odometry)
        self.description = f"dbenet odometry ({config.descriptor.name}, first scan's sensor frame)"
        self.reinitialisations = 0

    def pose(self, index: int, stamp_ns: int, frame_id: str, points: np.ndarray, times: np.ndarray | None
             ) -> np.ndarray | None:
        step = self.odometry.register_frame(points, stamp_ns * 1e-9, frame_id, times)
        self.reinitialisations += int(step.reinitialized)
        return step.pose if step.accepted or step.reinitialized else None
