"""A prior map's folder: writing what ``dbenet map`` built, reading it back as a :class:`PriorMap`.

Files in the map folder (:data:`MAP_FILES`):

- ``map.pcd``: the voxel map, binary PCD of x y z float64 (metres, map frame): UTM-sized
  coordinates keep sub-mm precision (:func:`dbenet_core.io_pcd.write_pcd`);
- ``trajectory_tum.txt``: T_map_sensor of every scan used, TUM lines ``stamp x y z qx qy qz qw``
  (the cloud's header stamp in seconds);
- ``map.json``: the metadata (format, map frame name, voxel size, counts, where the map came from);
- ``map.png``: the map seen from above with the trajectory (:mod:`.map_figure`).

:func:`read_map` needs only ``map.pcd``: a map made elsewhere reads with frame "map", no voxel
size and no trajectory. It refuses a map in another unit (:func:`check_scale`: the points' spacing
against map.json's voxel, or against metres without one) and, when asked, in another frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from dbenet_core.file_hashes import sha256_of_file
from dbenet_core.io import read_cloud, unwritable_reason
from dbenet_core.io_pcd import write_pcd
from dbenet_core.json_files import read_format_json
from dbenet_core.localization.errors import MapError
from dbenet_core.localization.map_build import DEFAULT_MAP_FRAME, MapBuild
from dbenet_core.localization.map_figure import plot_map
from dbenet_core.trajectory import Trajectory, read_trajectory, write_tum

MAP_PCD, TRAJECTORY_TUM, MAP_JSON, MAP_PNG = "map.pcd", "trajectory_tum.txt", "map.json", "map.png"
MAP_FILES = (MAP_PCD, TRAJECTORY_TUM, MAP_JSON, MAP_PNG)
FORMAT_NAME = "dbenet-map"
FORMAT_VERSION = 1
SPACING_SAMPLE = 1000
"""Map points (seeded) whose nearest neighbour measures the map's point spacing."""
SPACING_LIMITS = (0.25, 4.0)
"""x map.json's voxel: the median spacing of a voxel map's points (one point a voxel, the mean of
its points: 0.6-0.8 voxel measured on the street and Hilti maps) outside which its points are not
in the voxel's unit."""
MAX_SPACING = 5.0
"""m: the largest median spacing of a map without map.json (a map in millimetres of 0.1 m voxels: 100)."""


@dataclass
class PriorMap:
    """A map read back: ``points`` [V, 3] float64 (metres, map frame ``frame``), ``voxel`` (m, None
    when unknown), the ``trajectory`` T_map_sensor it was built from (None when absent), the
    ``path`` of its map.pcd and the ``metadata`` of its map.json ({} when absent)."""

    points: np.ndarray
    frame: str
    voxel: float | None
    trajectory: Trajectory | None
    path: Path
    metadata: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def sha256(self) -> str:
        """Hex SHA-256 of map.pcd's bytes (what the submap cache is keyed by)."""
        return sha256_of_file(self.path)

    @cached_property
    def tree(self):
        """A KD-tree (scipy cKDTree) of :attr:`points`, built at first use."""
        from scipy.spatial import cKDTree

        return cKDTree(self.points)

    def near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the map points within ``radius`` m of ``centre`` [3] (map frame)."""
        return np.sort(np.asarray(self.tree.query_ball_point(np.asarray(centre, dtype=np.float64), radius), dtype=np.int64))


def check_map_folder(out_dir: Path | str, overwrite: bool = False) -> Path:
    """Check, before any work, that ``out_dir`` can take a map: a folder (or none yet) that can be
    written, without a map.pcd unless ``overwrite``. Returns it as a Path; MapError otherwise."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise MapError(f"--out {out_dir} is a file, not a folder")
    if (out_dir / MAP_PCD).exists() and not overwrite:
        raise MapError(f"--out {out_dir} already holds a {MAP_PCD}; pass --overwrite to replace the map")
    if (reason := unwritable_reason(out_dir)) is not None:
        raise MapError(f"--out {out_dir} cannot be written: {reason}")
    return out_dir


def write_map(out_dir: Path | str, build: MapBuild) -> dict[str, Path]:
    """Write ``build`` into ``out_dir`` (created when needed) as :data:`MAP_FILES`; map.pcd is
    written last under a temporary name and renamed, so a map.pcd is always whole. Returns
    {file name: path}. MapError when the folder cannot be written."""
    out_dir = Path(out_dir)
    paths = {name: out_dir / name for name in MAP_FILES}
    positions = build.trajectory.poses[:, :3, 3]
    metadata = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "frame": build.frame, "voxel_m": build.voxel,
        "points": len(build.points), "scans_used": len(build.trajectory), "clouds_read": build.clouds_read,
        "points_read": build.points_read, "left_out": build.left_out, "reinitialisations": build.reinitialisations,
        "bag": build.bag, "topic": build.topic, "pose_source": build.pose_source, "range_m": list(build.range_m),
        "bounds_m": [build.points.min(axis=0).tolist(), build.points.max(axis=0).tolist()],
        "path_length_m": float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()),
        "build_seconds": build.seconds, "notes": build.notes,
    }
    partial = out_dir / f".{MAP_PCD}.partial"
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_tum(paths[TRAJECTORY_TUM], build.trajectory)
        paths[MAP_JSON].write_text(json.dumps(metadata, indent=2) + "\n")
        title = f"{len(build.points)} points ({build.voxel:g} m voxels), {len(build.trajectory)} scans, {build.frame}"
        plot_map(paths[MAP_PNG], build.points, positions, build.voxel, title)
        write_pcd(partial, build.points)
        partial.replace(paths[MAP_PCD])
    except OSError as error:
        partial.unlink(missing_ok=True)
        raise MapError(f"cannot write the map into {out_dir}: {error.strerror or error}") from None
    return paths


def read_map(path: Path | str, frame: str | None = None) -> PriorMap:
    """The map of a map folder or of its map.pcd (``path``): points in float64, with map.json's
    frame and voxel and trajectory_tum.txt's poses when they are beside it. MapError for a folder
    without map.pcd, an unreadable map.json, a map whose frame is not ``frame`` (when given: the
    frame the caller publishes in) or whose points are not in metres (:func:`check_scale`); the
    PCD's own errors (PointCloudIOError) and the trajectory's (TrajectoryError) as they are."""
    path = Path(path)
    pcd = path / MAP_PCD if path.is_dir() else path
    if not pcd.is_file():
        raise MapError(f"no map at {path}: expected a map folder holding {MAP_PCD}, or a .pcd file")
    folder = pcd.parent
    has_metadata = (folder / MAP_JSON).is_file()
    metadata = read_format_json(folder / MAP_JSON, FORMAT_NAME, FORMAT_VERSION, MapError) if has_metadata else {}
    cloud = read_cloud(pcd)
    trajectory = read_trajectory(folder / TRAJECTORY_TUM) if (folder / TRAJECTORY_TUM).is_file() else None
    prior_map = PriorMap(cloud.points, str(metadata.get("frame", DEFAULT_MAP_FRAME)), metadata.get("voxel_m"),
                         trajectory, pcd, metadata)
    if frame is not None and prior_map.frame != frame:
        raise MapError(f"{pcd}: the map is in frame {prior_map.frame!r} ({MAP_JSON}), not {frame!r} as expected")
    check_scale(prior_map)
    return prior_map


def check_scale(prior_map: PriorMap) -> None:
    """MapError when the median distance between neighbouring map points (of
    :data:`SPACING_SAMPLE`) says the points are not in metres: outside :data:`SPACING_LIMITS` x
    map.json's voxel, or above :data:`MAX_SPACING` without a voxel. Maps of under 100 points pass."""
    points = prior_map.points
    if len(points) < 100:
        return
    sample = points[np.random.default_rng(0).choice(len(points), min(SPACING_SAMPLE, len(points)), replace=False)]
    spacing = float(np.median(prior_map.tree.query(sample, k=2)[0][:, 1]))
    voxel = prior_map.voxel
    if voxel is not None and not SPACING_LIMITS[0] * voxel <= spacing <= SPACING_LIMITS[1] * voxel:
        raise MapError(f"{prior_map.path}: its points lie a median {spacing:.4g} apart, but {MAP_JSON} says "
                       f"{voxel:g} m voxels: the points are in another unit (millimetres?) or {MAP_JSON} is "
                       "not this map's")
    if voxel is None and spacing > MAX_SPACING:
        raise MapError(f"{prior_map.path}: its points lie a median {spacing:.4g} apart, over {MAX_SPACING:g} m: "
                       "the map is not in metres (millimetres?)")
