"""A voxel grid that accumulates points scan by scan in memory bounded by the map, not the scans.

Each occupied voxel keeps the sum of its points (float64, relative to the grid's ``origin``) and
their count; the map's point of a voxel is their mean. Voxels are keyed by their integer indices
packed into one int64 (21 bits an axis: about +-1.05 million voxels from the origin, +-105 km at
0.1 m). A scan is reduced to its voxels at once and buffered; the buffer is merged into the sorted
accumulated voxels whenever it holds as many voxels as they do (at least :data:`MIN_MERGE_VOXELS`),
so memory stays within a few times the map's voxels (about 180 bytes a voxel at the peak, merges
included: docs/LOCALIZATION.md) and merging costs O(V log V) amortised. A place seen again adds
counts, never voxels.
"""

from __future__ import annotations

import numpy as np

from dbenet_core.localization.errors import MapError

AXIS_BITS = 21
AXIS_OFFSET = 1 << (AXIS_BITS - 1)  # index + offset is in [0, 2**21)
MIN_MERGE_VOXELS = 1 << 20


class VoxelGridError(MapError):
    """Points that the grid cannot hold: outside its index range, or not finite."""


class VoxelGrid:
    """Voxel means of the points added: ``voxel`` edge (m) and ``origin`` [3] (m, float64, the
    frame of the points: a map in UTM keeps its precision, sums are kept relative to it)."""

    def __init__(self, voxel: float, origin: np.ndarray) -> None:
        if not voxel > 0:
            raise VoxelGridError(f"the voxel size must be positive, got {voxel}")
        self.voxel = float(voxel)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3))
        self._counts = np.zeros(0, dtype=np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_voxels = 0
        self.points_added = 0

    def add(self, local: np.ndarray) -> None:
        """Add ``[N, 3]`` points given relative to :attr:`origin` (metres, the grid's axes)."""
        local = np.asarray(local, dtype=np.float64).reshape(-1, 3)
        if len(local) == 0:
            return
        if not np.isfinite(local).all():
            raise VoxelGridError("points with NaN or infinite coordinates cannot be added to the map")
        keys = self._pack(np.floor(local / self.voxel).astype(np.int64))
        self._pending.append(_reduce(keys, local, np.ones(len(keys), dtype=np.int64)))
        self._pending_voxels += len(self._pending[-1][0])
        self.points_added += len(local)
        if self._pending_voxels >= max(len(self._keys), MIN_MERGE_VOXELS):
            self._merge()

    def __len__(self) -> int:
        """The number of occupied voxels."""
        self._merge()
        return len(self._keys)

    def means(self) -> np.ndarray:
        """The mean point of every occupied voxel, ``[V, 3]`` float64 in the points' frame (origin
        added back), in key order."""
        self._merge()
        return self.origin + self._sums / self._counts[:, None]

    def counts(self) -> np.ndarray:
        """How many points fell in each voxel, ``[V]`` int64, in the order of :meth:`means`."""
        self._merge()
        return self._counts.copy()

    def _pack(self, indices: np.ndarray) -> np.ndarray:
        shifted = indices + AXIS_OFFSET
        if shifted.min() < 0 or shifted.max() >= 1 << AXIS_BITS:
            reach = AXIS_OFFSET * self.voxel
            raise VoxelGridError(f"points lie more than {reach:.0f} m from the map's origin along an axis "
                                 f"(at most {AXIS_OFFSET} voxels of {self.voxel:g} m); use a larger voxel")
        return (shifted[:, 0] << (2 * AXIS_BITS)) | (shifted[:, 1] << AXIS_BITS) | shifted[:, 2]

    def _merge(self) -> None:
        if not self._pending:
            return
        parts = [(self._keys, self._sums, self._counts), *self._pending]
        self._keys, self._sums, self._counts = _reduce(*(np.concatenate(column) for column in zip(*parts)))
        self._pending, self._pending_voxels = [], 0


def _reduce(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One row per distinct key (sorted): the sums and counts of its rows added up."""
    unique, inverse = np.unique(keys, return_inverse=True)
    total = np.zeros((len(unique), 3))
    for axis in range(3):
        total[:, axis] = np.bincount(inverse, weights=sums[:, axis], minlength=len(unique))
    return unique, total, np.bincount(inverse, weights=counts, minlength=len(unique)).astype(np.int64)
