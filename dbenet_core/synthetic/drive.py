"""Synthetic LiDAR drives: a street scene, a vehicle trajectory at a fixed rate, and its scans."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.meshes import SceneMesh, pose
from dbenet_core.synthetic.options import check_count, seeded_generators, split_options
from dbenet_core.synthetic.sensors import Raycaster, SpinningLidar
from dbenet_core.synthetic.street import Centreline, Ground, StreetLayout, street_scene


@dataclass
class Drive:
    """Scans of one drive and their ground truth.

    ``scans[i]``: [N_i, 4] float32 (x, y, z, intensity) in the sensor frame of scan i (metres);
    ``poses[i]``: T_world_sensor (4 x 4) of scan i; ``times[i]``: seconds since the first scan;
    ``mesh``: the street the scans were cast against (world frame).
    """

    scans: list[np.ndarray]
    poses: np.ndarray
    times: np.ndarray
    mesh: SceneMesh | None = None


@dataclass
class DriveOptions:
    """Trajectory of a drive: mean ``speed`` (m/s), scan ``rate_hz``, sensor height over the road,
    lateral ``lane_offset`` from the road centre (m, negative = right), road ``max_curvature`` (1/m),
    the street ``margin`` (m) built before the first and after the last pose, people on the sidewalks
    and stopped vehicles in the lanes per 100 m of road, the mean distance between side-street
    crossings (m; 0 for none), and the ``lidar`` (e.g.
    ``lidar_models.lidar_model("vlp16")``)."""

    speed: float = 10.0
    rate_hz: float = 10.0
    sensor_height: float = 1.73
    lane_offset: float = -1.75
    max_curvature: float = 1.0 / 80.0
    margin: float = 80.0
    people_per_100m: float = 0.0
    vehicles_per_100m: float = 0.0
    crossing_spacing: float = 0.0
    lidar: SpinningLidar = field(default_factory=SpinningLidar)

    def __post_init__(self) -> None:
        if not (self.speed >= 0.0 and self.rate_hz > 0.0 and self.margin >= 0.0 and self.max_curvature >= 0.0):
            raise SyntheticError(
                f"need speed >= 0, rate_hz > 0, margin >= 0, max_curvature >= 0; got {self.speed}, "
                f"{self.rate_hz}, {self.margin}, {self.max_curvature}"
            )


def vehicle_poses(centreline: Centreline, ground: Ground, options: DriveOptions, num_scans: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """T_world_sensor [T, 4, 4] and times [T] (s) of a vehicle following the road at a varying speed.

    The sensor yaws with the road and pitches / rolls with the terrain slope under it.
    """
    times = np.arange(num_scans) / options.rate_hz
    phase = rng.uniform(0.0, 2.0 * np.pi)
    # speed v (1 + 0.1 sin(2 pi t / 20 + phase)), integrated exactly: the path is the same at any rate
    arc_length = options.speed * (times - 0.1 * 20.0 / (2.0 * np.pi)
                                  * (np.cos(2.0 * np.pi * times / 20.0 + phase) - np.cos(phase)))
    poses = np.empty((num_scans, 4, 4))
    for i, s in enumerate(arc_length):
        xy, heading = centreline.frame(float(s), options.lane_offset)
        forward = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-forward[1], forward[0]])
        gradient = ground.gradient(xy)
        z = float(ground.height(xy)) + options.sensor_height
        poses[i] = pose(heading, (xy[0], xy[1], z), roll=np.arctan(gradient @ left), pitch=-np.arctan(gradient @ forward))
    return poses, times


def generate_drive(num_scans: int = 100, seed: int = 0, progress: bool = False, stream: int = 0, **options) -> Drive:
    """A street drive of ``num_scans`` LiDAR scans at ``rate_hz`` along a random street.

    ``options`` are fields of :class:`DriveOptions` or of :class:`SpinningLidar` (e.g.
    ``azimuth_resolution_deg=0.36``). Deterministic in (``seed``, ``stream``): drive k of a set is stream k.
    """
    num_scans = check_count("num_scans", num_scans)
    drive_fields, lidar_fields = split_options(options, DriveOptions, SpinningLidar)
    drive_options = DriveOptions(**drive_fields)
    lidar = SpinningLidar(**{**vars(drive_options.lidar), **lidar_fields})
    scene_rng, path_rng, sensor_rng = seeded_generators(seed, 3, stream=stream)
    length = (num_scans - 1) * drive_options.speed * 1.1 / drive_options.rate_hz
    centreline = Centreline.random(-drive_options.margin, length + drive_options.margin, scene_rng,
                                   max_curvature=drive_options.max_curvature)
    ground = Ground.random(scene_rng)
    layout = StreetLayout(road_half_width=scene_rng.uniform(5.5, 7.5), sidewalk_width=scene_rng.uniform(2.0, 4.0),
                          people_per_100m=drive_options.people_per_100m,
                          vehicles_per_100m=drive_options.vehicles_per_100m,
                          crossing_spacing=drive_options.crossing_spacing)
    mesh = street_scene(centreline, ground, layout, scene_rng)
    poses, times = vehicle_poses(centreline, ground, drive_options, num_scans, path_rng)
    raycaster = Raycaster(mesh)
    scans = [lidar.scan(raycaster, T, sensor_rng) for T in tqdm(poses, desc="scans", unit="scan", disable=not progress)]
    return Drive(scans=scans, poses=poses, times=times, mesh=mesh)
