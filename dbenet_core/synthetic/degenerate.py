"""LiDAR sequences in geometrically degenerate places, for odometry tests and benchmarks.

- ``"corridor"``: two smooth walls at y = +-2 m, a floor at z = -1.2 m and a ceiling at z = +1.8 m,
  nothing else: translation along x is unobservable by ICP;
- ``"tunnel"``: the same shape 6 m wide (y = +-3 m) and 5 m high (z = -1.2 .. +3.8 m) with small boxes
  (niches, pillars, cable boxes) on the walls about every 12 m, alternating sides: x is weakly
  observable, only while a box is in range;
- ``"ground"``: one flat plane at z = -1.5 m: x, y and yaw are unobservable.

The sensor (Velodyne frame: x forward, y left, z up) starts at the world origin and moves forward
at a constant speed, yawing at a constant rate (0 by default: straight along +x). Scans are
returned as a :class:`Drive` with exact T_world_sensor poses (world frame, metres).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from dbenet_core.synthetic.drive import Drive
from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.meshes import MeshBuilder, SceneMesh, box, height_field, pose
from dbenet_core.synthetic.options import check_count, seeded_generators, split_options
from dbenet_core.synthetic.sensors import Raycaster, SpinningLidar

DegenerateKind = Literal["corridor", "tunnel", "ground"]

# Cross-sections of the walled kinds: half width, floor and ceiling heights (m, world frame).
TUBES = {"corridor": (2.0, -1.2, 1.8), "tunnel": (3.0, -1.2, 3.8)}
GROUND_HEIGHT = -1.5  # m, world z of the "ground" plane
GROUND_SIZE = 400.0  # m, smallest side of the "ground" plane
MARGIN = 60.0  # m of scene built before the first and after the last pose
FEATURE_SPACING = 12.0  # m between the tunnel's wall boxes (before jitter)
FEATURE_SIZE = (0.5, 0.6, 1.0)  # m: along the wall, out of the wall, height
CLEARANCE = 0.5  # m the path keeps from the walls of a corridor and the boxes of a tunnel
# Fields of SpinningLidar that differ from its HDL-64 defaults: a 32-beam sensor, fast to cast.
LIDAR_DEFAULTS = {
    "num_beams": 32, "elevation_max_deg": 15.0, "elevation_min_deg": -25.0, "azimuth_resolution_deg": 0.4,
    "max_range": 50.0, "min_range": 0.5, "range_noise": 0.01, "dropout": 0.02,
}


def _number(name: str, value: object) -> float:
    """``value`` as a finite float, or :class:`SyntheticError`."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SyntheticError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(number):
        raise SyntheticError(f"{name} must be a finite number, got {value!r}")
    return number


def _plane(size_a: float, size_b: float) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle of ``size_a`` (x) by ``size_b`` (y) metres in the z = 0 plane, centred; two triangles."""
    return height_field(np.array([-size_a, size_a]) / 2, np.array([-size_b, size_b]) / 2, np.zeros((2, 2)))


def constant_rate_poses(num_scans: int, rate_hz: float, speed: float, yaw_rate_deg: float,
                        acceleration: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """T_world_sensor [T, 4, 4] and times [T] (s): from the origin, forward at ``speed`` (m/s,
    changing by ``acceleration`` m/s^2 until it reaches 0) while yawing at ``yaw_rate_deg`` (deg/s)
    about z, so the path is a line (0) or a circular arc."""
    times = np.arange(num_scans) / rate_hz
    yaw = np.radians(yaw_rate_deg) * times
    moving = np.minimum(times, speed / -acceleration) if acceleration < 0 else times
    distance = speed * moving + acceleration * moving**2 / 2.0  # arc length, m
    x = distance * np.sinc(yaw / np.pi)  # sin(yaw) / yaw_rate, without dividing by 0
    y = distance * np.sin(yaw / 2) * np.sinc(yaw / (2 * np.pi))  # (1 - cos(yaw)) / yaw_rate
    poses = np.stack([pose(float(a), (float(px), float(py), 0.0)) for a, px, py in zip(yaw, x, y)])
    return poses, times


def tube_scene(kind: str, x_range: tuple[float, float], rng: np.random.Generator) -> SceneMesh:
    """Walls, floor and ceiling of a corridor or tunnel spanning ``x_range`` (m, world frame); a
    tunnel also gets boxes on alternating walls, about every :data:`FEATURE_SPACING` metres."""
    half_width, floor, ceiling = TUBES[kind]
    length, middle, height = x_range[1] - x_range[0], sum(x_range) / 2, ceiling - floor
    builder = MeshBuilder()
    gray = (0.6, 0.6, 0.6)
    builder.add(_plane(length, 2 * half_width), pose(0.0, (middle, 0.0, floor)), 0.3, gray)
    builder.add(_plane(length, 2 * half_width), pose(0.0, (middle, 0.0, ceiling)), 0.4, gray)
    for side in (-1.0, 1.0):  # roll 90 deg turns the plane's y extent into z: a wall at y = side * half_width
        builder.add(_plane(length, height), pose(0.0, (middle, side * half_width, floor + height / 2), roll=np.pi / 2),
                    0.5, gray)
    if kind == "tunnel":
        along, out, tall = FEATURE_SIZE
        side = rng.choice([-1.0, 1.0])
        for x in np.arange(x_range[0] + FEATURE_SPACING / 2, x_range[1], FEATURE_SPACING):
            # one box at a time, so a longer tunnel from the same seed starts with the same boxes
            jitter, bottom = rng.uniform(-0.25, 0.25) * FEATURE_SPACING, floor + rng.uniform(0.0, 1.5)
            centre = (x + jitter, side * (half_width - out / 2), bottom + tall / 2)
            builder.add(box(along, out, tall), pose(0.0, centre), 0.8, (0.8, 0.7, 0.2))
            side = -side
    return builder.build()


def ground_scene(x_range: tuple[float, float], y_range: tuple[float, float]) -> SceneMesh:
    """A flat square at z = :data:`GROUND_HEIGHT` (world frame), at least :data:`GROUND_SIZE` metres
    wide and :data:`MARGIN` metres beyond ``x_range`` and ``y_range`` (m); two triangles."""
    size = max(GROUND_SIZE, x_range[1] - x_range[0] + 2 * MARGIN, y_range[1] - y_range[0] + 2 * MARGIN)
    builder = MeshBuilder()
    builder.add(_plane(size, size), pose(0.0, (sum(x_range) / 2, sum(y_range) / 2, GROUND_HEIGHT)), 0.3, (0.4, 0.4, 0.4))
    return builder.build()


def generate_degenerate(kind: DegenerateKind, num_scans: int = 30, rate_hz: float = 10.0, speed: float = 5.0,
                        seed: int = 0, *, yaw_rate_deg: float = 0.0, acceleration: float = 0.0,
                        **lidar_options) -> Drive:
    """``num_scans`` LiDAR scans at ``rate_hz`` (Hz) of a sensor moving at ``speed`` (m/s) through a
    degenerate place ``kind`` (see the module docstring), its speed changing by ``acceleration``
    (m/s^2, a hostile case for a constant-velocity prior), yawing at ``yaw_rate_deg`` (deg/s, a gentle
    curve; in a corridor or tunnel the path must keep :data:`CLEARANCE` metres from the walls and boxes).

    ``lidar_options`` override fields of :class:`SpinningLidar` (defaults: :data:`LIDAR_DEFAULTS`).
    Scans are in the sensor frame, ``poses`` exact T_world_sensor, ``times`` s since the first scan.
    Deterministic in ``seed``; raises :class:`SyntheticError` on invalid arguments.
    """
    kinds = get_args(DegenerateKind)
    if kind not in kinds:
        raise SyntheticError(f"unknown degenerate kind {kind!r}; expected one of {list(kinds)}")
    num_scans = check_count("num_scans", num_scans)
    rate_hz, speed = _number("rate_hz", rate_hz), _number("speed", speed)
    yaw_rate_deg, acceleration = _number("yaw_rate_deg", yaw_rate_deg), _number("acceleration", acceleration)
    if rate_hz <= 0.0 or speed < 0.0:
        raise SyntheticError(f"need rate_hz > 0 and speed >= 0; got {rate_hz}, {speed}")
    (lidar_fields,) = split_options(lidar_options, SpinningLidar)
    lidar = SpinningLidar(**{**LIDAR_DEFAULTS, **lidar_fields})
    scene_rng, sensor_rng = seeded_generators(seed, 2)
    poses, times = constant_rate_poses(num_scans, rate_hz, speed, yaw_rate_deg, acceleration)
    x_range = (float(poses[:, 0, 3].min()) - MARGIN, float(poses[:, 0, 3].max()) + MARGIN)
    if kind == "ground":
        mesh = ground_scene(x_range, (float(poses[:, 1, 3].min()), float(poses[:, 1, 3].max())))
    else:
        half_width = TUBES[kind][0]
        allowed = half_width - CLEARANCE - (FEATURE_SIZE[1] if kind == "tunnel" else 0.0)
        drift = float(np.abs(poses[:, 1, 3]).max())
        if drift > allowed:
            raise SyntheticError(f"with yaw_rate_deg={yaw_rate_deg} the path drifts {drift:.2f} m sideways in the "
                                 f"{2 * half_width:g} m wide {kind}; at most {allowed:g} m is allowed")
        mesh = tube_scene(kind, x_range, scene_rng)
    raycaster = Raycaster(mesh)
    scans = [lidar.scan(raycaster, T, sensor_rng) for T in poses]
    return Drive(scans=scans, poses=poses, times=times, mesh=mesh)
