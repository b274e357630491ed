"""Which submaps a scan may come from, and from where: a search of every submap's height-binned
occupancy over every yaw and horizontal shift of the scan's (a ranking of the global search).

The scan and each submap become occupancy grids of :data:`CELL` m cells in x-y and
:data:`HEIGHT_BINS` bins of :data:`HEIGHT_BIN` m in z (from :data:`LOWEST` m about the sensor or the
submap's keyframe), :data:`GRID` cells a side. For each of the yaws :data:`YAW_STEP_DEG` apart the
scan's grid (its points within :data:`SCAN_RADIUS` m) is cross-correlated with a submap's by FFT,
every shift at once, summed over the height bins: the score of a submap is the largest fraction
of the scan's occupied cells that land on occupied cells of the submap, and its peak is a pose
guess (to about a cell and a yaw step). Unlike counts of descriptor matches, which are about
alike for every submap of a self-similar street, the search compares the layout of the whole
scan, is rotation-invariant (about z) and tolerates the scan's offset from the keyframe.

The submaps' spectra are computed once (:class:`PlaceIndex`); a search costs the scan's
:data:`YAW_STEP_DEG`-spaced grids and one product and inverse FFT per yaw and submap.

Frames: a submap's grid is in its frame (T_map_submap), the scan's in the sensor frame rotated
by the yaw; guesses are T_map_sensor; metres, degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft

from dbenet_core.geometry import make_transform
from dbenet_core.localization.map_files import PriorMap
from dbenet_core.localization.submaps import Submap

CELL = 1.0
"""m: the x-y cell of the occupancy grids."""
HEIGHT_BIN = 1.0
"""m: the z bin of the occupancy grids."""
LOWEST = -2.5
"""m: the lowest z (sensor or keyframe frame) in the grids: the ground under a vehicle's or a
person's sensor, and what stands on it."""
HEIGHT_BINS = 8
"""z bins of the grids: from :data:`LOWEST` to :data:`LOWEST` + 8 m."""
GRID = 96
"""Cells a side of the grids (96 m): a submap's :data:`SUBMAP_RADIUS` and the scan's
:data:`SCAN_RADIUS` together fit without the circular correlation wrapping at the shifts that matter."""
SCAN_RADIUS = 20.0
"""m: the scan's points compared (beyond, a scan taken away from the keyframe leaves the submap)."""
SUBMAP_RADIUS = 28.0
"""m: at most this much of each submap (in x-y about its keyframe) is compared."""
YAW_STEP_DEG = 6.0
"""deg: the yaws of the scan tried (a step's half is about a cell at :data:`SCAN_RADIUS` / 2)."""
SCAN_VOXEL = 0.5
"""m: the scan is reduced to one point a voxel of this size before its grids are drawn."""
PEAKS = 3
"""Alignments kept a submap: its strongest local maxima over yaw and shift (another place of a
repeated street within the submap is one)."""
PEAK_SEPARATION = 2
"""Cells (and yaw steps): two kept alignments of a submap differ by more than this in shift or yaw."""
PEAK_POOL = 64
"""The strongest overlaps of a submap among which its :data:`PEAKS` are chosen."""


@dataclass
class PlaceMatch:
    """An alignment of a scan with a submap: the ``submap`` index, the ``score`` (fraction of the
    scan's occupied cells on the submap's, in [0, 1]) and the ``pose`` guess T_map_sensor."""

    submap: int
    score: float
    pose: np.ndarray


def occupancy(points: np.ndarray, radius: float) -> np.ndarray:
    """The [GRID, GRID, HEIGHT_BINS] float32 occupancy of ``points`` [N, 3] (metres) within
    ``radius`` m of the z axis, the origin at the grid's centre."""
    points = np.asarray(points, dtype=np.float64)
    keep = np.einsum("ij,ij->i", points[:, :2], points[:, :2]) < radius**2
    cells = np.floor(points[keep, :2] / CELL).astype(np.int64) + GRID // 2
    heights = np.floor((points[keep, 2] - LOWEST) / HEIGHT_BIN).astype(np.int64)
    inside = (heights >= 0) & (heights < HEIGHT_BINS) & np.all((cells >= 0) & (cells < GRID), axis=1)
    grid = np.zeros((GRID, GRID, HEIGHT_BINS), dtype=np.float32)
    grid[cells[inside, 0], cells[inside, 1], heights[inside]] = 1.0
    return grid


def voxel_centres(points: np.ndarray, voxel: float, radius: float) -> np.ndarray:
    """The centres [M, 3] of the ``voxel``-m voxels that hold ``points`` [N, 3] (metres) within
    ``radius`` m of the z axis."""
    points = np.asarray(points, dtype=np.float64)
    points = points[np.einsum("ij,ij->i", points[:, :2], points[:, :2]) < radius**2]
    cells = np.floor(points / voxel).astype(np.int64)
    low = cells.min(axis=0) if len(cells) else np.zeros(3, dtype=np.int64)
    span = cells.max(axis=0) - low + 1 if len(cells) else np.ones(3, dtype=np.int64)
    keys = np.unique(np.ravel_multi_index((cells - low).T, span))
    return (np.stack(np.unravel_index(keys, span), axis=1) + low) * voxel + voxel / 2


def _yaw(angle: float) -> np.ndarray:
    cosine, sine = np.cos(angle), np.sin(angle)
    return np.array([[cosine, -sine, 0.0], [sine, cosine, 0.0], [0.0, 0.0, 1.0]])


class PlaceIndex:
    """The occupancy spectra of ``submaps`` (their points read from ``prior_map``), for :meth:`search`."""

    def __init__(self, prior_map: PriorMap, submaps: list[Submap]) -> None:
        self.submaps = submaps
        self.spectra = np.stack([scipy.fft.rfft2(occupancy(submap.points(prior_map), min(submap.radius, SUBMAP_RADIUS)),
                                                 axes=(0, 1))[..., None] for submap in submaps])  # [S, X, Y, Z, 1]
        self.yaws = np.radians(np.arange(0.0, 360.0, YAW_STEP_DEG))

    def search(self, points: np.ndarray) -> list[PlaceMatch]:
        """The :data:`PEAKS` strongest alignments of the scan ``points`` [N, 3] (sensor frame,
        metres) with every submap, the highest score first (ties by submap index): a submap's
        first is its rank."""
        points = voxel_centres(points, SCAN_VOXEL, SCAN_RADIUS)
        grids = [occupancy(points @ _yaw(yaw).T, SCAN_RADIUS) for yaw in self.yaws]
        counts = np.array([max(float(grid.sum()), 1.0) for grid in grids])
        # [X, Y, yaws, Z]: the sum over the height bins of each product is one batched matrix product
        scan_spectra = np.ascontiguousarray(np.conj(scipy.fft.rfft2(np.stack(grids), axes=(1, 2))).transpose(1, 2, 0, 3))
        matches = []
        for submap, spectrum in zip(self.submaps, self.spectra):
            product = np.matmul(scan_spectra, spectrum)[..., 0].transpose(2, 0, 1)
            overlap = scipy.fft.irfft2(product, s=(GRID, GRID), axes=(1, 2)) / counts[:, None, None]
            for yaw, shift, score in _peaks(overlap):
                guess = make_transform(_yaw(self.yaws[yaw]), [*(shift * CELL), 0.0])
                matches.append(PlaceMatch(submap.index, score, submap.pose @ guess))
        return sorted(matches, key=lambda match: (-match.score, match.submap))


def _peaks(overlap: np.ndarray) -> list[tuple[int, np.ndarray, float]]:
    """(yaw index, shift in cells [2], score) of the :data:`PEAKS` strongest alignments in
    ``overlap`` [yaws, GRID, GRID], each more than :data:`PEAK_SEPARATION` from those before it."""
    flat = overlap.ravel()
    pool = np.argpartition(-flat, min(PEAK_POOL, len(flat) - 1))[:PEAK_POOL]
    kept: list[tuple[int, np.ndarray, float]] = []
    for index in pool[np.argsort(-flat[pool], kind="stable")]:
        yaw, row, column = np.unravel_index(int(index), overlap.shape)
        shift = (np.array([row, column]) + GRID // 2) % GRID - GRID // 2
        steps = len(overlap)
        if all(np.abs(shift - other).max() > PEAK_SEPARATION
               or min(abs(yaw - other_yaw), steps - abs(yaw - other_yaw)) > PEAK_SEPARATION
               for other_yaw, other, _ in kept):
            kept.append((int(yaw), shift, float(flat[index])))
            if len(kept) == PEAKS:
                break
    return kept
