"""Handheld LiDAR walks through industrial sites (Hilti-like), and LiDAR sequences of any site and sensor.

A walk follows the site's path (:mod:`site`) at walking speed with the scanner held at chest to head
height; it sways in roll and pitch by a few degrees, bobs with the steps and looks left and right
around the walking direction. Scans are returned as a :class:`Drive` (sensor frame: x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from dbenet_core.synthetic.drive import Drive, generate_drive
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.lidar_models import lidar_model
from dbenet_core.synthetic.meshes import pose
from dbenet_core.synthetic.options import check_count, seeded_generators, split_options
from dbenet_core.synthetic.sensors import Raycaster, SpinningLidar
from dbenet_core.synthetic.site import resample_path, site_scene

SITES = ("street", "industrial")
STREET_CROWD = {"people_per_100m": 4.0, "vehicles_per_100m": 1.5, "crossing_spacing": 120.0}


@dataclass
class WalkOptions:
    """A handheld walk: ``speed`` (m/s), scan ``rate_hz`` (1 Hz keeps about 1.25 m between scans,
    like the Hilti keyframes of ``../shared/data/train/hilti_os0``), scanner height over the floor
    (m), sway amplitudes, the largest constant tilt of the scanner in the hand and the look-around
    amplitude (degrees), and the ``lidar`` (an OS0-64 by default)."""

    speed: float = 1.25
    rate_hz: float = 1.0
    sensor_height: float = 1.6
    sway_deg: float = 4.0
    tilt_deg: float = 8.0
    look_around_deg: float = 25.0
    lidar: SpinningLidar = field(default_factory=lambda: lidar_model("os0-64"))

    def __post_init__(self) -> None:
        if not (self.speed > 0.0 and self.rate_hz > 0.0 and self.sensor_height > 0.0):
            raise SyntheticError(f"need speed, rate_hz and sensor_height > 0; got {self.speed}, {self.rate_hz}, "
                                 f"{self.sensor_height}")


def handheld_poses(waypoints: np.ndarray, options: WalkOptions, num_scans: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """T_world_sensor [T, 4, 4] and times [T] (s) along the path ``waypoints`` [K, 2] (metres)."""
    times = np.arange(num_scans) / options.rate_hz
    step = options.speed / options.rate_hz
    path = resample_path(waypoints, step * 0.25)
    if len(path) < 4 * (num_scans - 1) + 2:
        raise SyntheticError(f"the site's path is too short for {num_scans} scans of {step:.2f} m")
    index = np.minimum(np.arange(num_scans) * 4, len(path) - 2)
    tangent = path[index + 1] - path[index]
    phases = rng.uniform(0.0, 2.0 * np.pi, size=5)
    t = times * options.speed  # metres walked
    look = np.radians(options.look_around_deg) * np.sin(2.0 * np.pi * t / rng.uniform(6.0, 12.0) + phases[0])
    sway = np.radians(options.sway_deg)
    roll = sway * np.sin(2.0 * np.pi * t / rng.uniform(3.0, 6.0) + phases[1]) + rng.normal(0.0, sway / 4, num_scans)
    tilt = np.radians(options.tilt_deg) * rng.uniform(-1.0, 1.0, 2)
    roll = roll + tilt[0]
    pitch = tilt[1] + sway * np.sin(2.0 * np.pi * t / rng.uniform(4.0, 8.0) + phases[2]) + rng.normal(0.0, sway / 4, num_scans)
    height = options.sensor_height + 0.1 * np.sin(2.0 * np.pi * t / 15.0 + phases[3]) + rng.normal(0.0, 0.02, num_scans)
    poses = np.stack([pose(float(np.arctan2(d[1], d[0]) + a), (p[0], p[1], z), roll=float(r), pitch=float(q))
                      for d, a, p, z, r, q in zip(tangent, look, path[index], height, roll, pitch)])
    return poses, times


def generate_site_walk(num_scans: int = 30, seed: int = 0, progress: bool = False, stream: int = 0,
                       **options) -> Drive:
    """A handheld walk of ``num_scans`` scans through a random industrial site (corridors, halls,
    stairs, pipes, machines, racks, people). ``options``: fields of :class:`WalkOptions` or of
    :class:`SpinningLidar` (applied to the walk's ``lidar``). Deterministic in (``seed``, ``stream``)."""
    num_scans = check_count("num_scans", num_scans)
    walk_fields, lidar_fields = split_options(options, WalkOptions, SpinningLidar)
    walk = WalkOptions(**walk_fields)
    lidar = SpinningLidar(**{**vars(walk.lidar), **lidar_fields})
    scene_rng, path_rng, sensor_rng = seeded_generators(seed, 3, stream=stream)
    length = (num_scans - 1) * walk.speed / walk.rate_hz + 5.0
    mesh, waypoints = site_scene(scene_rng, length)
    poses, times = handheld_poses(waypoints, walk, num_scans, path_rng)
    raycaster = Raycaster(mesh)
    scans = [lidar.scan(raycaster, T, sensor_rng) for T in tqdm(poses, desc="scans", unit="scan", disable=not progress)]
    return Drive(scans=scans, poses=poses, times=times, mesh=mesh)


def generate_lidar_sequence(site: str, sensor: str, num_scans: int, seed: int = 0, stream: int = 0,
                            progress: bool = False, **lidar_options) -> Drive:
    """One LiDAR sequence: a drive down a street with people, traffic and side streets (``site="street"``, 10 Hz,
    10 m/s) or a handheld walk through an industrial site (``"industrial"``, 1 Hz, 1.25 m/s), scanned
    by the model ``sensor`` of :data:`lidar_models.LIDAR_MODELS` with ``lidar_options`` overrides."""
    if site not in SITES:
        raise SyntheticError(f"unknown site {site!r}; expected one of {list(SITES)}")
    lidar = lidar_model(sensor, **lidar_options)
    if site == "street":
        return generate_drive(num_scans, seed=seed, progress=progress, stream=stream, lidar=lidar, **STREET_CROWD)
    return generate_site_walk(num_scans, seed=seed, progress=progress, stream=stream, lidar=lidar)
