"""``dbenet map``'s work: every cloud of a bag, at its pose, accumulated into a voxel map.

Clouds are read in bag order from a rosbag2 (sqlite3 / mcap) or ROS 1 bag with
:func:`msg_tools.bags.iter_pointclouds` (non-finite points dropped by the decoder; a malformed
cloud is left out and counted; a damaged bag is read as far as it can be). Each cloud is cropped to
the registration config's range ``[min_range, max_range]`` m around the sensor, moved into the map
frame with its pose T_map_sensor (:mod:`dbenet_core.localization.scan_poses`: a pose file, a pose
topic of the bag, or the project's odometry) and added to a :class:`VoxelGrid` anchored at the first
pose's position, so memory grows with the map's extent, never with the number of scans.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbenet_core.bag_poses import read_bag_poses
from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.errors import InputError
from dbenet_core.localization import DEFAULT_MAP_VOXEL
from dbenet_core.localization.errors import MapError
from dbenet_core.localization.scan_poses import IndexedPoses, OdometryPoses, ScanPoses, StampedPoses
from dbenet_core.localization.voxel_grid import VoxelGrid
from dbenet_core.pointcloud import crop_range
from dbenet_core.trajectory import Trajectory
from msg_tools.bags import MalformedCloud, ReadReport, count_messages, iter_pointclouds, pointcloud_topics

DEFAULT_MAP_FRAME = "map"  # the map frame's name when the pose source does not name it


@dataclass
class MapBuild:
    """A built map: ``points`` [V, 3] float64 (metres, map frame ``frame``; one point a voxel of
    ``voxel`` m, the mean of the points that fell in it), the ``trajectory`` T_map_sensor of every
    scan used (at its cloud's header stamp), where it came from, and what happened to the clouds
    (``notes``: what deserves a warning). ``seconds``: the build's wall time."""

    points: np.ndarray
    trajectory: Trajectory
    frame: str
    voxel: float
    bag: str
    topic: str
    pose_source: str
    range_m: tuple[float, float]
    clouds_read: int = 0
    points_read: int = 0
    left_out: list[str] = field(default_factory=list)
    reinitialisations: int = 0
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0


def choose_topic(bag: Path | str, topic: str | None) -> tuple[str, str | None]:
    """The PointCloud2 topic to map: ``topic`` when given (checked by the reader), else the first of
    the bag's PointCloud2 topics by name, with a note naming the others when there are several.
    MapError when the bag has none."""
    if topic is not None:
        return topic, None
    topics = pointcloud_topics(bag)
    if not topics:
        raise MapError(f"{bag}: no PointCloud2 topic")
    others = f"mapping {topics[0]}, the first of the PointCloud2 topics {', '.join(topics)} (--topic to choose)"
    return topics[0], others if len(topics) > 1 else None


def build_map(
    bag: Path | str,
    config: RegistrationConfig,
    *,
    topic: str | None = None,
    poses: Trajectory | None = None,
    pose_topic: str | None = None,
    voxel: float = DEFAULT_MAP_VOXEL,
    odometry: OdometryConfig | None = None,
    progress: bool = False,
) -> MapBuild:
    """The voxel map of ``bag``'s clouds on ``topic`` (default: :func:`choose_topic`).

    Poses: ``poses`` (a TUM trajectory, interpolated at the cloud stamps, or a KITTI one, one pose
    per cloud), else the bag's ``pose_topic`` (PoseStamped / PoseWithCovarianceStamped / Odometry /
    TFMessage: the pose of the clouds' frame, through /tf_static), else the project's odometry with
    ``config`` and ``odometry``. ``config``'s range crop applies to every cloud. Raises MapError
    (a bag without usable clouds, poses that do not cover a cloud, points beyond the grid), BagError,
    TrajectoryError."""
    started = time.perf_counter()
    if poses is not None and pose_topic is not None:
        raise MapError("give poses or a pose topic, not both")
    topic, topic_note = choose_topic(bag, topic)
    total = count_messages(bag, topic)
    report = ReadReport()
    clouds = iter_pointclouds(bag, topic, on_error="report", report=report)
    source: ScanPoses | None = None
    grid: VoxelGrid | None = None
    stamps, used_poses, left_out = [], [], []
    range_m = (config.voxel.min_range, config.voxel.max_range)
    points_read = clouds_read = 0
    for index, cloud in enumerate(tqdm(clouds, total=total, desc="map", unit="scan", disable=not progress)):
        clouds_read += 1
        if isinstance(cloud, MalformedCloud):
            left_out.append(f"cloud {index}: {cloud.error}")
            continue
        if source is None:
            source = _scan_poses(bag, cloud.frame_id, total, config, poses, pose_topic, odometry)
        xyz = cloud.cloud.xyz
        try:
            pose = source.pose(index, cloud.stamp_ns, cloud.frame_id, xyz, cloud.cloud.time)
        except MapError:
            raise
        except InputError as error:  # an unusable cloud for the odometry: left out, as replay refuses it
            left_out.append(f"cloud {index}: {error}")
            continue
        if pose is None:
            left_out.append(f"cloud {index}: the odometry has no pose for it")
            continue
        if grid is None:
            grid = VoxelGrid(voxel, pose[:3, 3])
        kept = crop_range(xyz, *range_m).astype(np.float64)
        grid.add(kept @ pose[:3, :3].T + (pose[:3, 3] - grid.origin))
        points_read += len(kept)
        stamps.append(cloud.stamp_ns)
        used_poses.append(pose)
    if grid is None or len(grid) == 0:
        reasons = "; ".join(left_out[:3]) or "no cloud on the topic"
        raise MapError(f"{bag}: no cloud of {topic} could be mapped ({reasons})")
    frame = source.world or DEFAULT_MAP_FRAME
    dropped = f"{len(left_out)} of {clouds_read} clouds left out (map.json lists why)" if left_out else None
    notes = [note for note in (topic_note, dropped, _restarts(source.reinitialisations)) if note] + report.notes
    return MapBuild(grid.means(), Trajectory(stamps, used_poses, source.description, frame), frame, voxel, str(bag),
                    topic, source.description, range_m, clouds_read, points_read, left_out,
                    source.reinitialisations, notes, time.perf_counter() - started)


def _scan_poses(bag: Path | str, cloud_frame: str, clouds: int, config: RegistrationConfig,
                poses: Trajectory | None, pose_topic: str | None, odometry: OdometryConfig | None) -> ScanPoses:
    if poses is not None:
        return IndexedPoses(poses, clouds) if poses.stamps_ns is None else StampedPoses(poses)
    if pose_topic is not None:
        return StampedPoses(read_bag_poses(bag, pose_topic, cloud_frame, to_frame=cloud_frame))
    return OdometryPoses(config, odometry)


def _restarts(reinitialisations: int) -> str | None:
    if not reinitialisations:
        return None
    return (f"the odometry re-initialised {reinitialisations} time(s): the scans after each restart continue "
            "from the last pose and may not line up with the map before it")
