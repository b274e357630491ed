"""Sensor models that ray-cast a :class:`SceneMesh`: a pinhole depth camera and a spinning LiDAR.

All rays of one frame are cast in a single batched ``RaycastingScene.cast_rays`` call. Returned
points are in the sensor frame (metres):
- depth camera: OpenCV camera frame (x right, y down, z forward);
- LiDAR: Velodyne frame (x forward, y left, z up), KITTI's convention.
``T_world_sensor`` maps sensor-frame points into the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.meshes import SceneMesh


@dataclass
class Hits:
    """First intersections of a batch of rays (``t`` in units of each ray's direction length)."""

    t: np.ndarray  # [M] float32, inf where nothing was hit
    triangle: np.ndarray  # [M] int64 index into the scene's triangles, -1 where nothing was hit
    cos_incidence: np.ndarray  # [M] float32 |cos| of the angle between ray and surface normal


class Raycaster:
    """Casts batched rays against one scene mesh and looks up the hit triangles' materials."""

    def __init__(self, mesh: SceneMesh) -> None:
        self.mesh = mesh
        self._scene = mesh.raycasting_scene()

    def cast(self, origin_world: np.ndarray, directions_world: np.ndarray) -> Hits:
        """Cast rays from one world-frame ``origin_world`` [3] along ``directions_world`` [M, 3]."""
        rays = np.empty((len(directions_world), 6), dtype=np.float32)
        rays[:, :3] = origin_world
        rays[:, 3:] = directions_world
        answer = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = answer["t_hit"].numpy()
        hit = np.isfinite(t)
        triangle = np.where(hit, answer["primitive_ids"].numpy().astype(np.int64), -1)
        normals = answer["primitive_normals"].numpy()
        lengths = np.linalg.norm(directions_world, axis=1)
        cos_incidence = np.abs(np.einsum("ij,ij->i", normals, directions_world)) / np.maximum(lengths, 1e-12)
        return Hits(t=t, triangle=triangle, cos_incidence=np.where(hit, cos_incidence, 0.0).astype(np.float32))

    def surface_colors(self, points_world: np.ndarray) -> np.ndarray:
        """RGB [N, 3] float32 of the triangle closest to each world-frame point [N, 3] (metres)."""
        query = o3d.core.Tensor(np.ascontiguousarray(points_world, dtype=np.float32))
        triangle = self._scene.compute_closest_points(query)["primitive_ids"].numpy().astype(np.int64)
        return np.asarray(self.mesh.colors[triangle], dtype=np.float32)


def rotate(vectors: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``vectors`` [M, 3] rotated by the 3 x 3 ``R`` (einsum: unlike ``@`` it does not hit BLAS
    thread contention on a loaded machine, where it is about 8 times faster for M ~ 1e5)."""
    return np.einsum("ij,kj->ik", vectors, R)


def _check_pose(T_world_sensor: np.ndarray) -> np.ndarray:
    T = np.asarray(T_world_sensor, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SyntheticError(f"T_world_sensor must be a finite 4 x 4 matrix, got shape {T.shape}")
    return T


@dataclass
class DepthCamera:
    """Pinhole depth camera (Kinect-like), OpenCV frame; depths in metres along the optical axis.

    Depth noise is Gaussian in z with sigma = ``noise_base + noise_quadratic * (z - noise_offset)^2``
    (Kinect v1 model). A return is missing with probability ``dropout``, beyond the depth limits,
    and where the ray meets the surface at more than ``max_incidence_deg`` from its normal.
    ``stride`` keeps every stride-th pixel in both image directions (fewer rays, same field of view).
    """

    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    stride: int = 1
    min_depth: float = 0.5
    max_depth: float = 4.0
    noise_base: float = 0.0012
    noise_quadratic: float = 0.0019
    noise_offset: float = 0.4
    dropout: float = 0.02
    max_incidence_deg: float = 80.0

    def __post_init__(self) -> None:
        if self.stride < 1 or self.width < 1 or self.height < 1:
            raise SyntheticError(f"camera width, height and stride must be >= 1, got {self.width}, {self.height}, {self.stride}")
        if not 0.0 < self.min_depth < self.max_depth:
            raise SyntheticError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        """Standard deviation (metres) of the depth noise at depth ``z`` (metres)."""
        return self.noise_base + self.noise_quadratic * (z - self.noise_offset) ** 2

    def pixel_rays(self) -> np.ndarray:
        """Ray directions [M, 3] in the camera frame with z = 1, so a hit distance is a depth."""
        u, v = np.meshgrid(np.arange(0, self.width, self.stride), np.arange(0, self.height, self.stride))
        x = (u.ravel() - self.cx) / self.fx
        y = (v.ravel() - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=1)

    def capture(self, raycaster: Raycaster, T_world_camera: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One noisy depth frame: points [N, 3] float32 in the camera frame and their colours [N, 3]."""
        T = _check_pose(T_world_camera)
        rays = self.pixel_rays()
        hits = raycaster.cast(T[:3, 3], rotate(rays, T[:3, :3]))
        valid = (
            (hits.t >= self.min_depth) & (hits.t <= self.max_depth)
            & (hits.cos_incidence >= np.cos(np.radians(self.max_incidence_deg)))
            & (rng.random(len(rays)) >= self.dropout)
        )
        z = hits.t[valid].astype(np.float64)
        z_noisy = z + rng.normal(size=z.shape) * self.depth_sigma(z)
        points = rays[valid] * z_noisy[:, None]
        colors = raycaster.mesh.colors[hits.triangle[valid]]
        return points.astype(np.float32), colors


@dataclass
class SpinningLidar:
    """Spinning multi-beam LiDAR (HDL-64-like), Velodyne frame; ranges in metres.

    ``num_beams`` beams spread evenly over the elevations ``elevation_max_deg`` .. ``elevation_min_deg``,
    or, when ``elevations_deg`` is given, one beam per listed elevation (degrees, a real sensor's
    table; see :mod:`dbenet_core.synthetic.lidar_models`); one column every ``azimuth_resolution_deg``.
    Range noise is Gaussian with ``range_noise`` metres. A return is missing with probability
    ``dropout``, more often with range (kept with probability exp(-``attenuation`` x range), range in
    metres), outside ``min_range`` .. ``max_range``, and at grazing incidence beyond
    ``max_incidence_deg``; rays that cross ``ego_box`` (the vehicle carrying the sensor, a box in the
    sensor frame) return nothing. Intensity = reflectivity x cos(incidence) plus
    ``intensity_noise``, clipped to [0, 1] and quantised to 0.01 like KITTI's reflectance.
    The scan is taken at one instant (no motion distortion).
    """

    num_beams: int = 64
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.8
    azimuth_resolution_deg: float = 0.18
    min_range: float = 2.5
    max_range: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.03
    max_incidence_deg: float = 86.0
    intensity_noise: float = 0.03
    elevations_deg: tuple[float, ...] | None = None
    attenuation: float = 0.0
    ego_box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def __post_init__(self) -> None:
        if self.elevations_deg is not None:
            self.elevations_deg = tuple(float(e) for e in self.elevations_deg)
            self.num_beams = len(self.elevations_deg)
        if self.num_beams < 1:
            raise SyntheticError(f"num_beams must be >= 1, got {self.num_beams}")
        if not 0.0 < self.azimuth_resolution_deg <= 360.0:
            raise SyntheticError(f"azimuth_resolution_deg must be in (0, 360], got {self.azimuth_resolution_deg}")
        if not 0.0 <= self.min_range < self.max_range:
            raise SyntheticError(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")

    def elevations(self) -> np.ndarray:
        """Beam elevations (degrees above the sensor's xy plane) [num_beams], in ring order."""
        if self.elevations_deg is not None:
            return np.asarray(self.elevations_deg)
        return np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.num_beams)

    def beam_directions(self) -> np.ndarray:
        """Unit ray directions [num_beams * columns, 3] in the sensor frame, beam-major (ring order)."""
        elevation = np.radians(self.elevations())
        columns = int(round(360.0 / self.azimuth_resolution_deg))
        azimuth = np.radians(np.arange(columns) * (360.0 / columns))
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)

    def blocked_by_ego(self, directions: np.ndarray) -> np.ndarray:
        """Whether each ray [M, 3] (sensor frame, from the origin) crosses ``ego_box`` (min and max
        corners, metres, sensor frame): the carrying vehicle's body, whose returns are not kept."""
        low, high = (np.asarray(corner, dtype=np.float64) for corner in self.ego_box)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = low / directions, high / directions
        near = np.nanmax(np.minimum(t0, t1), axis=1)
        far = np.nanmin(np.maximum(t0, t1), axis=1)
        return (far >= np.maximum(near, 0.0)) & (far > 0.0)

    def range_loss(self, ranges: np.ndarray) -> np.ndarray:
        """Probability [M] that a return at ``ranges`` (metres; inf where nothing was hit) is lost to attenuation."""
        if self.attenuation == 0.0:
            return np.zeros(len(ranges))
        return 1.0 - np.exp(-self.attenuation * np.where(np.isfinite(ranges), ranges, 0.0))

    def scan(self, raycaster: Raycaster, T_world_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One noisy scan: [N, 4] float32 (x, y, z, intensity) in the sensor frame."""
        T = _check_pose(T_world_sensor)
        directions = self.beam_directions()
        hits = raycaster.cast(T[:3, 3], rotate(directions, T[:3, :3]))
        valid = (
            (hits.t >= self.min_range) & (hits.t <= self.max_range)
            & (hits.cos_incidence >= np.cos(np.radians(self.max_incidence_deg)))
            & (rng.random(len(directions)) >= self.dropout + (1.0 - self.dropout) * self.range_loss(hits.t))
        )
        if self.ego_box is not None:
            valid &= ~self.blocked_by_ego(directions)
        ranges = hits.t[valid] + rng.normal(scale=self.range_noise, size=int(valid.sum()))
        reflectivity = raycaster.mesh.reflectivity[hits.triangle[valid]]
        intensity = reflectivity * hits.cos_incidence[valid] + rng.normal(scale=self.intensity_noise, size=len(ranges))
        scan = np.empty((len(ranges), 4), dtype=np.float32)
        scan[:, :3] = directions[valid] * ranges[:, None]
        scan[:, 3] = np.round(np.clip(intensity, 0.0, 1.0), 2)
        return scan
