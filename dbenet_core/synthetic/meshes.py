"""Triangle-mesh primitives and the scene mesh that the synthetic sensors ray-cast against.

All coordinates are metres. A primitive is returned centred on the origin of its own frame and
placed into the world with a 4 x 4 rigid transform (``T_world_object``). Every triangle carries a
material: a reflectivity in [0, 1] (LiDAR intensity) and an RGB colour in [0, 1] (depth-camera
fragments).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import open3d as o3d

from dbenet_core.synthetic.errors import SyntheticError


@dataclass
class SceneMesh:
    """A static world as one triangle soup with per-triangle materials (world frame, metres)."""

    vertices: np.ndarray  # [V, 3] float32
    triangles: np.ndarray  # [F, 3] int32
    reflectivity: np.ndarray  # [F] float32 in [0, 1]
    colors: np.ndarray  # [F, 3] float32 in [0, 1]

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """An Open3D RaycastingScene holding this mesh as geometry 0."""
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
        )
        return scene

    def distance_to(self, points_world: np.ndarray) -> np.ndarray:
        """Unsigned distance (metres) from each world-frame point [N, 3] to the mesh surface."""
        query = o3d.core.Tensor(np.ascontiguousarray(points_world, dtype=np.float32))
        return self.raycasting_scene().compute_distance(query).numpy()


@dataclass
class MeshBuilder:
    """Accumulates placed primitives and their materials into a :class:`SceneMesh`."""

    _vertices: list[np.ndarray] = field(default_factory=list)
    _triangles: list[np.ndarray] = field(default_factory=list)
    _reflectivity: list[np.ndarray] = field(default_factory=list)
    _colors: list[np.ndarray] = field(default_factory=list)
    _num_vertices: int = 0

    def add(
        self,
        mesh: tuple[np.ndarray, np.ndarray],
        T_world_object: np.ndarray,
        reflectivity: float | np.ndarray,
        color: np.ndarray | tuple[float, float, float],
    ) -> None:
        """Place ``mesh`` = (vertices [V, 3] in the object frame, triangles [F, 3]) into the world.

        ``reflectivity`` is one value or one per triangle; ``color`` is one RGB triple for all triangles.
        """
        vertices, triangles = mesh
        placed = vertices @ T_world_object[:3, :3].T + T_world_object[:3, 3]
        self._vertices.append(placed.astype(np.float32))
        self._triangles.append(triangles.astype(np.int64) + self._num_vertices)
        self._reflectivity.append(np.broadcast_to(np.asarray(reflectivity, dtype=np.float32), (len(triangles),)).copy())
        self._colors.append(np.tile(np.asarray(color, dtype=np.float32), (len(triangles), 1)))
        self._num_vertices += len(vertices)

    def build(self) -> SceneMesh:
        """The accumulated scene; raises :class:`SyntheticError` when nothing was added."""
        if not self._vertices:
            raise SyntheticError("the scene is empty: no primitive was added")
        return SceneMesh(
            vertices=np.concatenate(self._vertices),
            triangles=np.concatenate(self._triangles).astype(np.int32),
            reflectivity=np.clip(np.concatenate(self._reflectivity), 0.0, 1.0),
            colors=np.clip(np.concatenate(self._colors), 0.0, 1.0),
        )


def pose(yaw: float = 0.0, translation: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
         roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """4 x 4 rigid transform R = Rz(yaw) Ry(pitch) Rx(roll) (radians), then ``translation`` (metres)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    T[:3, 3] = translation
    return T


_UNIT_CUBE_VERTICES = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)
_UNIT_CUBE_TRIANGLES = np.array([
    [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = -0.5, x = +0.5
    [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = -0.5, y = +0.5
    [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = -0.5, z = +0.5
], dtype=np.int32)


def box(size_x: float, size_y: float, size_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of the given extents (metres), centred on the origin."""
    return _UNIT_CUBE_VERTICES * np.array([size_x, size_y, size_z]), _UNIT_CUBE_TRIANGLES


@lru_cache(maxsize=None)
def _unit_cylinder(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=resolution, split=1)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int32)


@lru_cache(maxsize=None)
def _unit_sphere(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int32)


def cylinder(radius: float, height: float, resolution: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder along z (metres), centred on the origin; ``resolution`` segments around."""
    vertices, triangles = _unit_cylinder(resolution)
    return vertices * np.array([radius, radius, height]), triangles


def ellipsoid(radius_x: float, radius_y: float, radius_z: float, resolution: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Ellipsoid with the given semi-axes (metres), centred on the origin (a sphere when all are equal)."""
    vertices, triangles = _unit_sphere(resolution)
    return vertices * np.array([radius_x, radius_y, radius_z]), triangles


def torus(ring_radius: float, tube_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Torus in the xy plane (metres), centred on the origin."""
    mesh = o3d.geometry.TriangleMesh.create_torus(
        torus_radius=ring_radius, tube_radius=tube_radius, radial_resolution=20, tubular_resolution=10
    )
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int32)


def height_field(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid surface from 1-D ``x`` [W], ``y`` [H] coordinates and heights ``z`` [H, W] (metres), upward normals."""
    xx, yy = np.meshgrid(x, y)
    vertices = np.stack([xx.ravel(), yy.ravel(), z.ravel()], axis=1)
    width = len(x)
    corner = (np.arange(len(y) - 1)[:, None] * width + np.arange(width - 1)[None, :]).ravel()
    triangles = np.concatenate([
        np.stack([corner, corner + 1, corner + width + 1], axis=1),
        np.stack([corner, corner + width + 1, corner + width], axis=1),
    ]).astype(np.int32)
    return vertices, triangles
