"""The other poses that could explain a pair: the estimate against its strongest alternative.

A corridor, a tunnel or a row of identical shelves aligns in more than one place. Two searches look
for the alternatives of an estimate: RANSAC over the correspondences that the estimate misses
(:func:`dbenet_core.ransac.second_mode`), and a scan of the overlap over every horizontal shift
of the estimate (:func:`alias_poses`), because in a repeated structure the descriptors match the
aliases alike and the correspondences may hold no trace of the right place. Each
alternative is fitted like the estimate; :func:`strongest_mode` keeps the one with the largest
overlap and measures the ambiguity.

Frames: every transform is ``T_target_source`` of the centred keypoint clouds, metres.
"""

from __future__ import annotations

import numpy as np
from scipy import fft
from scipy.ndimage import maximum_filter
from scipy.spatial import cKDTree

from dbenet_core.config import RegistrationConfig
from dbenet_core.estimation import Fit, fit_pose, refine_each, residuals, root_mean_square
from dbenet_core.geometry import make_transform, transform_points
from dbenet_core.pointcloud import overlap_fraction, random_sample_indices
from dbenet_core.ransac import SECOND_MODE_SEPARATION, RansacEstimate, second_mode

ALIAS_SAMPLE = 1000
"""Source keypoints (a seeded sample) on which the alternatives are refined and compared."""
ALIAS_PEAKS = 4
"""Strongest peaks of the overlap over shifts that are fitted as alternatives."""
ALIAS_CELL_FACTOR = 2.0
"""x the RANSAC distance: the occupancy cell of the alias scan (coarser than the inlier distance,
so that a peak is found from a shift up to half a cell off; ICP then closes the rest)."""


def alias_poses(fit: Fit, source_points: np.ndarray, target_points: np.ndarray, config: RegistrationConfig) -> list[np.ndarray]:
    """Poses ``T_target_source`` shifted from ``fit``'s in the target frame's x-y plane to the
    :data:`ALIAS_PEAKS` strongest local maxima of the overlap over every such shift, more than
    :data:`~dbenet_core.ransac.SECOND_MODE_SEPARATION` RANSAC distances from the estimate. The
    overlap of a shift is the number of occupied cells (:data:`ALIAS_CELL_FACTOR` x the RANSAC
    distance) of the moved ``[N, 3]`` source that land on occupied target cells, for every shift
    at once (:func:`shift_overlaps`): a corridor or a row of pillars shows a peak at each alias,
    whatever direction it repeats in. Of equal neighbouring counts (a plateau), the shift first in
    x-major order is the peak."""
    cell = ALIAS_CELL_FACTOR * config.ransac_distance
    moved = transform_points(source_points, fit.transformation)
    low = np.minimum(moved.min(axis=0), target_points.min(axis=0))
    overlap, shifts = shift_overlaps(np.floor((moved - low) / cell).astype(np.int64),
                                     np.floor((target_points - low) / cell).astype(np.int64))
    order = np.arange(overlap.size, dtype=np.float64).reshape(overlap.shape)
    ranked = overlap - order / (2.0 * overlap.size)  # a plateau's first cell is its only maximum
    local_max = ranked >= maximum_filter(ranked, size=3, mode="constant", cval=-1.0)
    shifts = shifts * cell
    far = np.linalg.norm(shifts, axis=1) > SECOND_MODE_SEPARATION * config.ransac_distance
    candidates = np.flatnonzero(local_max.ravel() & far & (overlap.ravel() > 0.5))
    strongest = candidates[np.argsort(-overlap.ravel()[candidates], kind="stable")][:ALIAS_PEAKS]
    return [make_transform(np.eye(3), [*shifts[index], 0.0]) @ fit.transformation for index in strongest]


def shift_overlaps(source_cells: np.ndarray, target_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The number of ``[S, 3]`` occupied source cells (non-negative integer indices, repeats allowed) that a shift
    by whole cells in x and y lays on ``[T, 3]`` occupied target cells, for every shift at once:
    ``[X, Y]`` float64 integer counts and the ``[X * Y, 2]`` shifts (cells) of its flattened rows,
    x-major. By FFT cross-correlation of the two occupancy grids, one 2-d transform per z layer,
    the layers summed before the one inverse transform, zero-padded to at least twice the extent
    (linear, not circular, correlation) at a fast FFT length."""
    size = np.maximum(source_cells.max(axis=0), target_cells.max(axis=0)) + 1
    padded = tuple(fft.next_fast_len(int(2 * extent), real=True) for extent in size[:2])
    spectra = []
    for cells in (source_cells, target_cells):
        grid = np.zeros((size[2], *padded), dtype=np.float32)
        grid[cells[:, 2], cells[:, 0], cells[:, 1]] = 1.0
        spectra.append(fft.rfft2(grid))
    overlap = np.rint(fft.irfft2((spectra[1] * np.conj(spectra[0])).sum(axis=0), s=padded)).astype(np.float64)
    overlap = np.fft.fftshift(overlap)  # shift (0, 0) at the centre
    shifts = np.indices(padded).reshape(2, -1).T - np.array(padded) // 2
    return overlap, shifts


def strongest_mode(fit: Fit, source_points: np.ndarray, target_points: np.ndarray, source_matched: np.ndarray,
                   target_matched: np.ndarray, estimate: RansacEstimate, config: RegistrationConfig) -> tuple[Fit, float]:
    """The pose with the largest overlap among ``fit``'s and its alternatives (the correspondences'
    second mode, and the alias scan when the estimate was refined), and the ambiguity: the largest
    overlap of an alternative that lies more than
    :data:`~dbenet_core.ransac.SECOND_MODE_SEPARATION` RANSAC distances (RMS over the source
    points) from the chosen pose, over the chosen pose's; 0 when none does. The alternatives are
    refined and the overlaps compared on a seeded sample of :data:`ALIAS_SAMPLE` source points
    (at the distance ``fit.fitness`` is measured at); an alternative that wins is fitted again on
    every point."""
    refined = config.refine.method == "point_to_plane"
    distance = config.refine_distance if refined else config.ransac_distance
    sample = source_points[random_sample_indices(len(source_points), ALIAS_SAMPLE, config.match.seed)]
    tree = cKDTree(target_points)
    guesses = []
    pose, _ = second_mode(source_matched, target_matched, estimate.transformation, config, estimate.iterations)
    if pose is not None:
        guesses.append(pose)
    if refined:
        guesses += alias_poses(fit, source_points, target_points, config)
        guesses = refine_each(sample, target_points, guesses, config) if guesses else []
    poses = [fit.transformation] + guesses
    overlaps = [overlap_fraction(tree, transform_points(sample, candidate), distance) for candidate in poses]
    best = int(np.argmax(overlaps))
    separation = SECOND_MODE_SEPARATION * config.ransac_distance
    rivals = [overlap for candidate, overlap in zip(poses, overlaps)
              if root_mean_square(residuals(sample, transform_points(sample, candidate), poses[best])) > separation]
    ambiguity = max(rivals, default=0.0) / max(overlaps[best], 1e-12)
    if best == 0:
        return fit, ambiguity
    return fit_pose(source_points, target_points, source_matched, target_matched, [poses[best]], config), ambiguity

