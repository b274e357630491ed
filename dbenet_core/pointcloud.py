"""Cloud operations: range crop, seeded subsampling, Open3D clouds, voxel grid, normals, and the
viewpoint that a fragment's surfaces face (the SE(3) maths is in :mod:`dbenet_core.geometry`).

Points are ``[N, 3]`` arrays in metres, in the cloud's own frame (the sensor at its origin for a
scan); Open3D is imported only where a function needs it.
"""

from __future__ import annotations

import numpy as np


def crop_range(points: np.ndarray, min_range: float = 0.0, max_range: float = np.inf) -> np.ndarray:
    """Keep points whose distance to the frame origin (the sensor) is within ``[min_range, max_range]`` metres."""
    distance = np.linalg.norm(points, axis=1)
    return points[(distance >= min_range) & (distance <= max_range)]


def random_sample_indices(num_points: int, max_count: int | None, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``max_count`` of ``num_points`` items, drawn without replacement
    with a seeded generator; all indices when ``max_count`` is None or not below ``num_points``."""
    if max_count is None or num_points <= max_count:
        return np.arange(num_points)
    return np.sort(np.random.default_rng(seed).choice(num_points, size=max_count, replace=False))


def overlap_fraction(tree, points: np.ndarray, distance: float) -> float:
    """Fraction of ``points`` [N, 3] within ``distance`` metres of a point of ``tree`` (a
    ``scipy.spatial.cKDTree`` of the other cloud, same frame); 0 for no points."""
    if len(points) == 0:
        return 0.0
    found, _ = tree.query(points, distance_upper_bound=distance)
    return float(np.mean(np.isfinite(found)))


def to_open3d(points: np.ndarray):
    """An ``open3d.geometry.PointCloud`` holding ``[N, 3]`` points (copied to float64)."""
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def voxel_downsample(points: np.ndarray, voxel_size: float):
    """Open3D voxel-grid subsampling of ``[N, 3]`` points: an ``open3d.geometry.PointCloud`` with one
    point per occupied ``voxel_size`` (m) cell, the cell's centroid."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    return to_open3d(points).voxel_down_sample(voxel_size)


def estimate_normals(cloud, radius: float, max_nn: int, viewpoint: np.ndarray | None = None) -> None:
    """Estimate unit normals of an Open3D cloud in place (hybrid radius / k search, radius in metres),
    oriented towards ``viewpoint`` (metres, the cloud's frame; default its origin: the sensor /
    camera of a scan or fragment)."""
    import open3d as o3d

    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    cloud.orient_normals_towards_camera_location(np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64))


def _facing_score(candidates: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mean |cos| between each candidate's lines of sight to ``points`` and their unsigned normals."""
    sight = candidates[:, None, :] - points[None]
    return (np.abs(np.einsum("cpk,pk->cp", sight, normals)) / np.maximum(np.linalg.norm(sight, axis=2), 1e-9)).mean(axis=1)


def estimate_viewpoint(points: np.ndarray, voxel_size: float, seed: int = 0, samples: int = 1000) -> np.ndarray:
    """A position (metres, the points' frame) from which the surfaces of ``points`` face the viewer
    most squarely: where a depth camera that saw them may have stood. Normals oriented towards it
    agree with those oriented towards the true camera on about 80-98 % of the points of the real
    3DMatch and Kinect fragments whatever their pose, where the frame's origin stops being the
    camera once a cloud is moved (docs/MODELS.md). A grid search over the bounding box grown by 1 m,
    then 4 halving refinements, on ``samples`` seeded points of the ``voxel_size`` subsampling (1000
    orient as 3000 do on those fragments, to 0.5 %, in half the 0.25 s)."""
    import open3d as o3d

    cloud = voxel_downsample(points, voxel_size)
    if len(cloud.points) < 3:
        return np.zeros(3)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_size, max_nn=30))
    keep = random_sample_indices(len(cloud.points), samples, seed)
    sampled, normals = np.asarray(cloud.points)[keep], np.asarray(cloud.normals)[keep]
    low, high = sampled.min(axis=0) - 1.0, sampled.max(axis=0) + 1.0
    grid = np.stack(np.meshgrid(*[np.linspace(low[i], high[i], 10) for i in range(3)], indexing="ij"), axis=-1).reshape(-1, 3)
    best = grid[np.argmax(_facing_score(grid, sampled, normals))]
    step = (high - low) / 10.0
    offsets = np.stack(np.meshgrid(*[np.linspace(-1.0, 1.0, 5)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    for _ in range(4):
        candidates = best + offsets * step
        best = candidates[np.argmax(_facing_score(candidates, sampled, normals))]
        step = step / 2.0
    return best
