"""Kernel maps of sparse convolutions: which input site feeds which output site through which weight.

Sites are integer voxel coordinates ``(batch, x, y, z)`` (LongTensor ``[N, 4]``, x, y, z in voxels).
A kernel map lists, for every kernel offset ``k``, the pairs ``(in_row, out_row)`` with
``in_coords[in_row] == out_coords[out_row] + offset_k * offset_stride`` (same batch).

MinkowskiEngine semantics reproduced here, as read in ME's source (NVIDIA/MinkowskiEngine, v0.5):

- Kernel order and offsets (``src/kernel_region.hpp``, ``kernel_region::coordinate_at``): the flat
  index is decomposed x first (``i = ax + ay*k + az*k^2``); an odd kernel's offset is
  ``(a - k // 2) * dilation * tensor_stride``, an even kernel's ``a * dilation * tensor_stride``.
- Convolution (``src/coordinate_map_manager.cpp``, ``kernel_map`` with ``is_transpose == false``):
  the region is built with the *input* map's tensor stride and centred on each output site, so
  ``out[o] = sum_k W[k]^T x[o + offset_k * s_in]``: ``build_kernel_map(in, out, k, s_in)``.
- Strided output sites (``detail::stride_coordinate`` in ``src/coordinate_map.hpp``):
  ``floor(c / s_out) * s_out`` with ``s_out = s_in * stride``, duplicates merged
  (:meth:`KernelMapCache.strided_coords`).
- Transposed convolution (same function, ``is_transpose == true``): ME builds the map from the
  *output* (fine, stride ``s``) sites to the input (coarse) sites with the output's tensor stride,
  then swaps in and out (and reuses the strided convolution's map when it exists). So
  ``out[c] = sum_k W[k]^T x[c - offset_k * s]`` over coarse sites ``c - offset_k * s``: the
  adjoint of the strided convolution with the same weights, which on a dense grid is
  ``torch.nn.functional.conv_transpose3d(x, W', stride, padding=(k-1)//2, output_padding=stride-1)``
  read at the target sites (``W'[in, out, ax, ay, az] = W[ax + ay*k + az*k^2, in, out]``). Here:
  ``build_kernel_map(fine, coarse, k, s).transposed()``, the same cache entry as the encoder's.

Sites are packed into int64 keys on a padded box lattice (the linear index of the site in the
box), so ``key(o + d) == key(o) + key(d)`` for every kernel offset ``d`` and all offsets of a
kernel are looked up at once: in a dense int32 table over the box when the box has at most
``DENSE_TABLE_FACTOR`` cells per query (its int32 cells then cost at most 8x the int64 query keys),
otherwise by binary search in the sorted input keys. A map from a site set onto itself is
symmetric for odd kernels (offset ``K-1-k`` is offset ``k`` negated, with its pairs swapped) so
only half of its offsets are searched, and its centre offset is the identity.

Maps are cached per forward pass in a :class:`KernelMapCache`, keyed by the identity of the
coordinate tensors, so every layer on the same sites, and the transposed convolution that undoes
a strided one, reuses the same map. What a map derives for the convolution (its transpose, its
dense neighbour table) is computed once per map and kept on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from dbenet_core.sparse.errors import SparseTensorError

DENSE_TABLE_FACTOR = 16
_MAX_LATTICE_CELLS = 1 << 62


def kernel_offsets(kernel_size: int, device: torch.device | str = "cpu") -> Tensor:
    """Unit offsets ``[k**3, 3]`` (x, y, z) of a cubic kernel in MinkowskiEngine order.

    Flat index ``i = ax + ay*k + az*k**2`` (x fastest); per axis the offset is ``a - (k - 1) // 2``
    for odd ``k`` and ``a`` for even ``k`` (ME's region then starts at the output site). Multiply by
    the tensor stride to get voxel offsets.
    """
    steps = torch.arange(kernel_size, device=device)
    if kernel_size % 2:
        steps = steps - kernel_size // 2
    oz, oy, ox = torch.meshgrid(steps, steps, steps, indexing="ij")
    return torch.stack([ox.reshape(-1), oy.reshape(-1), oz.reshape(-1)], dim=1)


@dataclass(frozen=True)
class Lattice:
    """A box of sites ``origin + step * index`` in every batch, with int64 linear keys.

    ``key = ((b * nx + ix) * ny + iy) * nz + iz``; ``multipliers`` holds ``(nx*ny*nz, ny*nz, nz, 1)``.
    """

    origin: Tensor
    step: int
    multipliers: Tensor
    cells: int

    @classmethod
    def covering(cls, coords: list[Tensor], step: int, margin: int = 0) -> Lattice:
        """The smallest box holding every site of ``coords`` plus ``margin`` steps on each side.

        All x, y, z must be multiples of ``step``; batch ids are non-negative.
        """
        low = torch.stack([c.min(dim=0).values for c in coords]).min(dim=0).values
        high = torch.stack([c.max(dim=0).values for c in coords]).max(dim=0).values
        pad = torch.tensor([0, margin * step, margin * step, margin * step], device=low.device)
        low, high = low - pad, high + pad
        low[0] = 0
        divisor = torch.tensor([1, step, step, step], device=low.device)
        extent = [int(v) for v in ((high - low) // divisor + 1).tolist()]
        cells = math.prod(extent)
        if cells >= _MAX_LATTICE_CELLS:
            raise SparseTensorError(
                f"coordinates span {extent[1:]} sites in {extent[0]} batches: too large to index in int64"
            )
        multipliers = [extent[1] * extent[2] * extent[3], extent[2] * extent[3], extent[3], 1]
        return cls(low, step, torch.tensor(multipliers, device=low.device), cells)

    def keys(self, coords: Tensor) -> Tensor:
        """int64 keys ``[N]`` of sites ``[N, 4]`` inside the box."""
        relative = coords - self.origin
        if self.step != 1:
            relative[:, 1:] = relative[:, 1:] // self.step
        return (relative * self.multipliers).sum(dim=1)

    def offset_keys(self, offsets: Tensor) -> Tensor:
        """Key increments ``[K]`` of voxel offsets ``[K, 3]`` (multiples of ``step``)."""
        return ((offsets // self.step) * self.multipliers[1:]).sum(dim=1)


def unique_sites(coords: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Merge duplicate sites ``[N, 4]``.

    Returns ``(unique [M, 4], inverse [N], first [M])``: ``unique[inverse] == coords`` and
    ``first[j]`` is the lowest row of ``coords`` at site ``j``. Unique sites are sorted by batch,
    then x, y, z.
    """
    keys = Lattice.covering([coords], step=1).keys(coords)
    unique_keys, inverse = torch.unique(keys, return_inverse=True)
    rows = torch.arange(len(keys), device=coords.device)
    first = torch.full((len(unique_keys),), len(keys), dtype=torch.long, device=coords.device)
    first.scatter_reduce_(0, inverse, rows, reduce="amin")
    return coords[first], inverse, first


@dataclass(frozen=True)
class KernelMap:
    """Per kernel offset ``k``: rows ``in_rows[k]`` of the input feed rows ``out_rows[k]`` of the output.

    ``identity_offset`` names the offset (if any) whose pairs are every row onto itself in order,
    so the convolution can skip its gather and scatter. Within one offset both the input and the
    output rows are distinct (a site has at most one neighbour at a given offset).
    """

    in_rows: tuple[Tensor, ...]
    out_rows: tuple[Tensor, ...]
    num_in: int
    num_out: int
    identity_offset: int | None = None

    @cached_property
    def num_pairs(self) -> int:
        """Number of (input, output, offset) pairs: the convolution does ``2 * pairs * Cin * Cout`` FLOP."""
        return sum(len(rows) for rows in self.in_rows)

    @property
    def kernel_volume(self) -> int:
        """Number of kernel offsets ``K``."""
        return len(self.in_rows)

    @property
    def density(self) -> float:
        """Fraction of the ``num_out * K`` (output, offset) slots that hold a pair."""
        return self.num_pairs / max(self.num_out * self.kernel_volume, 1)

    @cached_property
    def neighbour_table(self) -> Tensor:
        """Index table ``[num_out, K]``: the input row feeding output ``o`` through offset ``k``, ``num_in`` where none.

        ``num_in`` addresses a shadow zero row appended to the input features (implicit GEMM). int32
        (half the memory of int64) unless the rows do not fit.
        """
        dtype = torch.int32 if self.num_in < torch.iinfo(torch.int32).max else torch.long
        table = torch.full((self.num_out, self.kernel_volume), self.num_in, dtype=dtype, device=self.in_rows[0].device)
        for k, (rows_in, rows_out) in enumerate(zip(self.in_rows, self.out_rows)):
            table[:, k].index_put_((rows_out,), rows_in.to(dtype))
        return table

    @cached_property
    def _transpose(self) -> KernelMap:
        transpose = KernelMap(self.out_rows, self.in_rows, self.num_out, self.num_in, self.identity_offset)
        transpose.__dict__["_transpose"] = self
        return transpose

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (the map of the adjoint convolution); built once."""
        return self._transpose


def _lookup(in_keys: Tensor, queries: Tensor, cells: int) -> Tensor:
    """Row of ``in_keys`` equal to each query key, -1 where none (same shape as ``queries``)."""
    if cells <= DENSE_TABLE_FACTOR * queries.numel():
        table = torch.full((cells,), -1, dtype=torch.int32, device=in_keys.device)
        table[in_keys] = torch.arange(len(in_keys), dtype=torch.int32, device=in_keys.device)
        return table[queries]
    sorted_keys, order = in_keys.sort()
    position = torch.searchsorted(sorted_keys, queries).clamp_(max=len(sorted_keys) - 1)
    return torch.where(sorted_keys[position] == queries, order[position], -1)


def build_kernel_map(in_coords: Tensor, out_coords: Tensor, kernel_size: int, offset_stride: int) -> KernelMap:
    """Kernel map: pairs with ``in_coords[i] == out_coords[o] + kernel_offsets[k] * offset_stride``.

    ``in_coords`` and ``out_coords`` are ``[N, 4]`` sites whose x, y, z are multiples of
    ``offset_stride``; passing the same tensor twice builds the map of a site set onto itself
    (symmetric for odd kernels, so only half the offsets are searched).
    """
    offsets = kernel_offsets(kernel_size, in_coords.device) * offset_stride
    reach = kernel_size // 2 if kernel_size % 2 else kernel_size - 1
    lattice = Lattice.covering([in_coords, out_coords], offset_stride, margin=reach)
    onto_itself = out_coords is in_coords
    symmetric = onto_itself and kernel_size % 2 == 1
    in_keys = lattice.keys(in_coords)
    out_keys = in_keys if onto_itself else lattice.keys(out_coords)
    volume = kernel_size**3
    deltas = lattice.offset_keys(offsets[: volume // 2] if symmetric else offsets)
    hits = _lookup(in_keys, out_keys[None, :] + deltas[:, None], lattice.cells)
    found = hits >= 0
    counts = found.sum(dim=1).tolist()
    flat = found.reshape(-1).nonzero().squeeze(1)
    in_rows = hits.reshape(-1)[flat].long().split(counts)
    out_rows = (flat % len(out_keys)).split(counts)
    if not symmetric:
        return KernelMap(tuple(in_rows), tuple(out_rows), len(in_keys), len(out_keys))
    every_row = torch.arange(len(in_keys), device=in_coords.device)
    return KernelMap(
        (*in_rows, every_row, *reversed(out_rows)),
        (*out_rows, every_row, *reversed(in_rows)),
        len(in_keys),
        len(in_keys),
        identity_offset=volume // 2,
    )


class KernelMapCache:
    """Kernel maps and strided site sets of one forward pass, keyed by coordinate-tensor identity.

    It keeps a reference to every coordinate tensor it has keyed, so ids stay unique while it lives;
    a new input :class:`~dbenet_core.sparse.SparseTensor` starts a new cache.
    """

    def __init__(self) -> None:
        self._kernel_maps: dict[tuple[int, int, int, int], tuple[Tensor, Tensor, KernelMap]] = {}
        self._strided: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}

    def __len__(self) -> int:
        """Number of kernel maps built so far."""
        return len(self._kernel_maps)

    def kernel_map(self, in_coords: Tensor, out_coords: Tensor, kernel_size: int, offset_stride: int) -> KernelMap:
        """The (cached) :func:`build_kernel_map` of these coordinate tensors."""
        key = (id(in_coords), id(out_coords), kernel_size, offset_stride)
        entry = self._kernel_maps.get(key)
        if entry is None:
            entry = (in_coords, out_coords, build_kernel_map(in_coords, out_coords, kernel_size, offset_stride))
            self._kernel_maps[key] = entry
        return entry[2]

    def strided_coords(self, coords: Tensor, stride: int) -> Tensor:
        """The (cached) unique sites ``floor(c / stride) * stride`` of ``coords`` (batch kept), sorted."""
        key = (id(coords), stride)
        entry = self._strided.get(key)
        if entry is None:
            coarse = coords.clone()
            coarse[:, 1:] = torch.div(coords[:, 1:], stride, rounding_mode="floor") * stride
            entry = (coords, unique_sites(coarse)[0])
            self._strided[key] = entry
        return entry[1]
