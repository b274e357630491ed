"""The features of a cloud: ``[N, 3]`` points -> range crop and seeded subsampling (the
preset's :class:`~dbenet_core.config.VoxelConfig`) -> centring on a grid-aligned origin ->
keypoints and descriptors (:func:`dbenet_core.descriptors.describe`), held as :class:`Features`;
what :func:`dbenet_core.registration.register_features` matches.

Points and keypoints are metres in the cloud's own frame (the sensor at its origin for a scan).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dbenet_core.config import RegistrationConfig
from dbenet_core.descriptors import describe
from dbenet_core.errors import InputError
from dbenet_core.pointcloud import crop_range, estimate_viewpoint, random_sample_indices


class RegistrationError(InputError):
    """Unusable input: an empty, malformed or non-finite cloud, or too few points for the estimator."""


@dataclass
class Features:
    """Keypoints ``[M, 3]`` float64 (metres, the cloud's own frame), descriptors ``[M, D]`` float32,
    and the seconds each preprocessing / descriptor stage took."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


def validate_points(points: np.ndarray, role: str = "cloud") -> np.ndarray:
    """``points`` as a float64 ``[N, 3]`` array; raises :class:`RegistrationError` naming ``role``
    when it is not ``N x 3`` (or more columns), is empty, or holds NaN / infinite coordinates."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3 or not np.issubdtype(array.dtype, np.number):
        raise RegistrationError(f"{role}: expected an N x 3 numeric array of points, got shape {array.shape} dtype {array.dtype}")
    if len(array) == 0:
        raise RegistrationError(f"{role}: the cloud is empty")
    finite = np.isfinite(array[:, :3]).all(axis=1)
    if not finite.all():
        raise RegistrationError(f"{role}: {int((~finite).sum())} of {len(array)} points have NaN or infinite coordinates")
    return np.ascontiguousarray(array[:, :3], dtype=np.float64)


def centre_of(points: np.ndarray) -> np.ndarray:
    """The mean of ``[N, 3]`` points, float64 metres. float32 holds 7 significant digits, so a
    cloud at map or UTM coordinates (1e5-1e6 m) is centred on it before any float32 stage; the
    pipeline then sees the same centred points wherever the cloud lies in its frame."""
    return np.asarray(points, dtype=np.float64).mean(axis=0)


DESCRIPTOR_GRID_VOXELS = 8
"""A cloud is described centred on the multiple of 8 voxels (the network's coarsest stride) nearest
to its mean, not on the mean itself: a shift by a fraction of a voxel moves every point against the
voxel grid and changes the voxelised input. On the shared 3DMatch fragments, which are already
voxelised at the indoor preset's 2.5 cm, centring on the exact mean lowered the shipped indoor
model's inlier ratio from 0.05-0.06 to 0.01-0.02; with the grid-aligned centre the network sees
the same voxels as at the cloud's own coordinates."""


def grid_centre(points: np.ndarray, cell: float) -> np.ndarray:
    """:func:`centre_of` rounded to a multiple of ``cell`` metres in each axis (float64)."""
    return np.round(centre_of(points) / cell) * cell


def warm_up(config: RegistrationConfig, seed: int = 0) -> float:
    """Describe a synthetic cloud once (a floor and two walls, 20 voxels apart, in metres of the
    preset's voxel) so that the first real cloud does not pay the first call's costs (model load,
    allocations, kernel selection); returns the seconds it took."""
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    extent = 200.0 * config.voxel_size
    floor = np.c_[rng.uniform(-extent, extent, (6000, 2)), np.full(6000, -0.1 * extent)]
    wall = np.c_[rng.uniform(-extent, extent, 6000), np.full(6000, 0.5 * extent), rng.uniform(-0.1, 0.4, 6000) * extent]
    side = wall[:, [1, 0, 2]] * [-1.0, 1.0, 1.0]
    compute_features(np.concatenate([floor, wall, side]) + [0.3 * extent, 0.0, 0.0], config, "warm-up")
    return time.perf_counter() - started


def compute_features(points: np.ndarray, config: RegistrationConfig, role: str = "cloud") -> Features:
    """Preprocess (range crop, ``max_points`` seeded subsampling) and describe ``[N, 3]`` points
    (metres, own frame). Raises :class:`RegistrationError` when the input is unusable or fewer
    keypoints remain than RANSAC samples (``ransac_n``)."""
    points = validate_points(points, role)
    started = time.perf_counter()
    voxel = config.voxel
    kept = crop_range(points, voxel.min_range, voxel.max_range)
    if voxel.max_points is not None:
        kept = kept[random_sample_indices(len(kept), voxel.max_points, config.match.seed)]
    if len(kept) == 0:
        raise RegistrationError(f"{role}: no points within range [{voxel.min_range}, {voxel.max_range}] m of the sensor")
    preprocessed = time.perf_counter()
    origin = grid_centre(kept, DESCRIPTOR_GRID_VOXELS * config.voxel_size)
    local = (kept - origin).astype(np.float32)
    if config.descriptor.viewpoint == "estimate":
        viewpoint = estimate_viewpoint(local, config.voxel_size, config.match.seed)
    else:
        viewpoint = -origin
    local_keypoints, descriptors = describe(local, config, viewpoint=viewpoint)
    keypoints = local_keypoints.astype(np.float64) + origin
    if len(keypoints) < config.ransac.ransac_n:
        raise RegistrationError(
            f"{role}: only {len(keypoints)} keypoints after {config.voxel_size} m voxelisation; "
            f"RANSAC needs at least {config.ransac.ransac_n}"
        )
    done = time.perf_counter()
    return Features(keypoints, descriptors, {"preprocess": preprocessed - started, "descriptor": done - preprocessed})
