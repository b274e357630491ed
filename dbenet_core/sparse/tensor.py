"""Sparse voxel tensors (MinkowskiEngine-style) and point quantisation into voxel coordinates."""

from __future__ import annotations

import numpy as np
import torch

from dbenet_core.sparse.errors import SparseTensorError
from dbenet_core.sparse.kernel_map import KernelMapCache, unique_sites


def _as_tensor(value: torch.Tensor | np.ndarray, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    raise SparseTensorError(f"{name} must be a torch tensor or numpy array, got {type(value).__name__}")


def _check_batch_ids(batch: torch.Tensor, name: str) -> None:
    if batch.dtype.is_floating_point or batch.dtype in (torch.bool, torch.complex64, torch.complex128):
        raise SparseTensorError(f"{name} must hold integers, got dtype {batch.dtype}")
    if len(batch) and int(batch.min()) < 0:
        raise SparseTensorError(f"{name} must be non-negative, got minimum {int(batch.min())}")


class SparseTensor:
    """Feature rows on integer voxel sites ``(batch, x, y, z)`` at a tensor stride (voxels).

    ``coords`` [N, 4] int (x, y, z multiples of ``stride``, no duplicate rows), ``feats`` [N, C] float on
    the same device. ``cache`` holds the kernel maps of one forward pass; tensors derived from this one
    (``replace``, convolutions) share it. A new cache is made when none is given.
    """

    def __init__(
        self,
        coords: torch.Tensor | np.ndarray,
        feats: torch.Tensor | np.ndarray,
        stride: int = 1,
        cache: KernelMapCache | None = None,
    ) -> None:
        coords = _as_tensor(coords, "coords")
        feats = _as_tensor(feats, "feats")
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise SparseTensorError(f"coords must have shape [N, 4] (batch, x, y, z), got {list(coords.shape)}")
        if coords.dtype.is_floating_point or coords.dtype == torch.bool:
            raise SparseTensorError(
                f"coords must be an integer tensor, got dtype {coords.dtype}; voxelise metric points with quantize()"
            )
        if len(coords) == 0:
            raise SparseTensorError("sparse tensor is empty (0 coordinates)")
        if feats.ndim != 2 or len(feats) != len(coords):
            raise SparseTensorError(f"feats must have shape [{len(coords)}, C], got {list(feats.shape)}")
        if not feats.dtype.is_floating_point:
            raise SparseTensorError(f"feats must be floating point, got dtype {feats.dtype}")
        if feats.device != coords.device:
            raise SparseTensorError(f"coords on {coords.device} but feats on {feats.device}")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise SparseTensorError(f"stride must be a positive int, got {stride!r}")
        coords = coords.long()
        _check_batch_ids(coords[:, 0], "batch ids (coords[:, 0])")
        if stride > 1 and bool((coords[:, 1:] % stride != 0).any()):
            raise SparseTensorError(f"coordinates must be multiples of the tensor stride {stride}")
        if len(unique_sites(coords)[0]) != len(coords):
            raise SparseTensorError("coords contain duplicate sites; merge them with quantize()")
        self._init(coords, feats, stride, cache if cache is not None else KernelMapCache())

    def _init(self, coords: torch.Tensor, feats: torch.Tensor, stride: int, cache: KernelMapCache) -> None:
        self.coords = coords
        self.feats = feats
        self.stride = stride
        self.cache = cache
        self._batch_size: int | None = None

    @classmethod
    def derived(cls, coords: torch.Tensor, feats: torch.Tensor, stride: int, cache: KernelMapCache) -> SparseTensor:
        """A tensor on already validated sites (from a convolution); skips the input checks."""
        tensor = cls.__new__(cls)
        tensor._init(coords, feats, stride, cache)
        return tensor

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """Same sites, stride and cache with new features [N, C']."""
        if feats.ndim != 2 or len(feats) != len(self.coords):
            raise SparseTensorError(f"replacement feats must have shape [{len(self.coords)}, C], got {list(feats.shape)}")
        return SparseTensor.derived(self.coords, feats, self.stride, self.cache)

    def same_sites(self, other: SparseTensor) -> bool:
        """True when ``other`` has the same coordinate rows in the same order and the same stride."""
        return self.stride == other.stride and (
            self.coords is other.coords
            or (self.coords.shape == other.coords.shape and bool(torch.equal(self.coords, other.coords)))
        )

    def __add__(self, other: SparseTensor) -> SparseTensor:
        """Element-wise feature sum of two tensors on the same sites (residual connections)."""
        if not isinstance(other, SparseTensor) or not self.same_sites(other):
            raise SparseTensorError("can only add sparse tensors on identical sites (same coords, order and stride)")
        return self.replace(self.feats + other.feats)

    @property
    def device(self) -> torch.device:
        """Device of coordinates and features."""
        return self.feats.device

    @property
    def batch_size(self) -> int:
        """Number of clouds in the batch (largest batch id + 1)."""
        if self._batch_size is None:
            self._batch_size = int(self.coords[:, 0].max()) + 1
        return self._batch_size

    def __len__(self) -> int:
        """Number of occupied sites."""
        return len(self.coords)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={len(self)}, channels={self.feats.shape[1]}, stride={self.stride}, "
            f"batch_size={self.batch_size}, device={self.device})"
        )


def quantize(
    points: torch.Tensor | np.ndarray,
    voxel_size: float,
    batch: torch.Tensor | np.ndarray | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Voxelise points [N, 3] (metres) into unique voxel coordinates ``floor(p / voxel_size)``.

    The division runs in the points' own dtype (float32 stays float32, like FCGF's numpy code), so
    boundary points fall into the same voxels as in the reference implementation.

    ``batch`` [N] gives each point's cloud index (default all 0). Returns ``(coords [M, 4] (batch, x, y, z)
    int64 sorted by batch then x, y, z; inverse [N] point -> voxel row; first [M] index of one point per voxel,
    the smallest)``, so ``coords[inverse]`` is each point's voxel and ``points[first]`` one point per voxel.
    """
    points = _as_tensor(points, "points")
    if points.ndim != 2 or points.shape[1] != 3:
        raise SparseTensorError(f"points must have shape [N, 3], got {list(points.shape)}")
    if len(points) == 0:
        raise SparseTensorError("cannot quantize an empty point cloud (0 points)")
    if not points.dtype.is_floating_point:
        points = points.double()
    if not bool(torch.isfinite(points).all()):
        raise SparseTensorError("points contain NaN or infinite values")
    if not voxel_size > 0:
        raise SparseTensorError(f"voxel_size must be positive (metres), got {voxel_size}")
    if batch is None:
        batch_ids = torch.zeros(len(points), dtype=torch.long, device=points.device)
    else:
        batch_ids = _as_tensor(batch, "batch")
        if batch_ids.shape != (len(points),):
            raise SparseTensorError(f"batch must have shape [{len(points)}], got {list(batch_ids.shape)}")
        _check_batch_ids(batch_ids, "batch")
        batch_ids = batch_ids.to(device=points.device, dtype=torch.long)
    cells = torch.floor(points / voxel_size).long()
    return unique_sites(torch.cat([batch_ids.unsqueeze(1), cells], dim=1))
