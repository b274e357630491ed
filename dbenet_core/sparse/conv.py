"""Sparse 3-D convolution (MinkowskiEngine-compatible): gather -> GEMM -> scatter-add per kernel offset, or one implicit GEMM.

Semantics, as confirmed in MinkowskiEngine's source (NVIDIA/MinkowskiEngine ``src/kernel_region.hpp``,
``src/coordinate_map.hpp``, ``src/coordinate_map_cpu.hpp``, ``src/coordinate_map_manager.cpp``):

- Kernel order: the region iterator advances axis 0 (x) fastest from the lower bound, so the flat
  index is ``i = ax + ay*k + az*k^2``; an odd kernel's region is ``c - (k//2) * s ... c + (k//2) * s``
  (offset ``a - (k-1)/2``), an even kernel's starts at ``c`` (offset ``a``). ``s`` is the tensor
  stride of the *input* map (the region is built with ``in_map.get_tensor_stride()``).
- ``kernel_map(in_map, out_map)`` sets the region bounds on each *output* coordinate and looks the
  region up in the input map, so a convolution is the cross-correlation
  ``out[c] = sum_k W[k]^T x[c + offset_k * s]`` with ``W`` stored [k^3, C_in, C_out].
- Stride 1: output on the input sites. Stride ``r``: output sites are ``floor(c / (r s)) * r s``
  (``stride_coordinate`` uses ``std::floor`` of the float quotient, so negatives round down),
  tensor stride ``r s``.
- Transposed, stride ``r``, from tensor stride ``r s`` to ``s``: ME builds the *forward* kernel map
  from the stride-``s`` output map to the stride-``r s`` input map (region stride ``s``) and swaps its
  in/out rows (``swap_in_out_map_functor``; it reuses the encoder's map when cached). So the transposed
  convolution is the adjoint of the strided one with the same map,
  ``out[f] = sum_k W[k]^T x[f - offset_k * s]``, which equals ``torch.nn.functional.conv_transpose3d``
  (weight ``[C_in, C_out, kx, ky, kz]``) on a dense grid restricted to the target sites. Here the
  output sites are those of a given target tensor (the encoder skip), so U-Net concatenation lines up.
- A kernel-size-1 ME weight is stored 2-D ``[C_in, C_out]``; the bias is ``[1, C_out]``.

The work and the memory scale with the number of kernel-map pairs, never with a dense grid. Gradients
for features and weights come from a custom autograd function that recomputes the gathers instead of
storing them.

Two evaluations of the same sum, chosen per map and channel count by :func:`uses_implicit_gemm`:
per kernel offset ``index_select -> mm -> index_add_`` (:func:`gather_gemm_scatter`), or an implicit
GEMM (:func:`implicit_gemm`) that gathers each output's ``K`` neighbours (a shadow zero row where there
is none) into ``[rows, K * C_in]`` and multiplies once by the weight reshaped ``[K * C_in, C_out]``,
in blocks of ``IMPLICIT_GEMM_ROWS`` output rows so the gathered block stays in cache.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from dbenet_core.sparse.errors import SparseTensorError
from dbenet_core.sparse.kernel_map import KernelMap
from dbenet_core.sparse.tensor import SparseTensor

IMPLICIT_GEMM_CHANNELS = 64
IMPLICIT_GEMM_ROWS = 1024


def _listed_offsets(kernel_map: KernelMap) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """``(offset, in_rows, out_rows)`` of every non-empty offset except the identity one."""
    return [
        (k, rows_in, rows_out)
        for k, (rows_in, rows_out) in enumerate(zip(kernel_map.in_rows, kernel_map.out_rows))
        if k != kernel_map.identity_offset and len(rows_in)
    ]


def uses_implicit_gemm(kernel_map: KernelMap, in_channels: int) -> bool:
    """True when the implicit GEMM is expected to beat one GEMM per offset for ``in_channels`` inputs.

    Cost model (measured per layer with bench/sparse_conv.py, 1 and 2 threads): a per-offset GEMM
    ``[pairs_k, C_in] @ [C_in, C_out]`` runs at roughly ``C_in / IMPLICIT_GEMM_CHANNELS`` of the
    GEMM peak below 64 input channels (too little work per loaded row) and pays a gather and a
    scatter-add per offset; the implicit GEMM runs near the peak but also multiplies the empty
    slots, ``1 / density`` times the pairs' work. So it is chosen when
    ``C_in < IMPLICIT_GEMM_CHANNELS * density`` (FCGF: conv1 ``C_in = 1`` with kernel 5, the
    stride-1 32-channel blocks; never the transposed maps, density ~0.1) and the kernel has more
    than one offset. The map size is no criterion: even at FCGF's 412 stride-8 sites, three small
    operators per offset cost less than the implicit GEMM's empty slots at 256 channels.
    """
    return kernel_map.kernel_volume > 1 and in_channels < IMPLICIT_GEMM_CHANNELS * kernel_map.density


def convolve(feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """``out[o] = sum over pairs (i, o, k) of feats[i] @ weight[k]``: [num_out, C_out] from [num_in, C_in]."""
    if uses_implicit_gemm(kernel_map, feats.shape[1]):
        return implicit_gemm(feats, weight, kernel_map)
    return gather_gemm_scatter(feats, weight, kernel_map)


def gather_gemm_scatter(feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """:func:`convolve` as ``index_select -> mm -> index_add_`` per kernel offset."""
    identity = kernel_map.identity_offset
    if identity is None:
        out = feats.new_zeros(kernel_map.num_out, weight.shape[2])
    else:
        out = torch.mm(feats, weight[identity])
    for k, rows_in, rows_out in _listed_offsets(kernel_map):
        out.index_add_(0, rows_out, torch.mm(feats.index_select(0, rows_in), weight[k]))
    return out


def _neighbour_blocks(feats: torch.Tensor, kernel_map: KernelMap) -> Iterator[tuple[slice, torch.Tensor]]:
    """``(output row slice, gathered [rows, K * C_in])`` per block of ``IMPLICIT_GEMM_ROWS`` output rows."""
    padded = torch.cat([feats, feats.new_zeros(1, feats.shape[1])])
    table = kernel_map.neighbour_table
    for start in range(0, kernel_map.num_out, IMPLICIT_GEMM_ROWS):
        block = table[start : start + IMPLICIT_GEMM_ROWS]
        yield slice(start, start + len(block)), padded.index_select(0, block.reshape(-1)).view(len(block), -1)


def implicit_gemm(feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """:func:`convolve` as one GEMM of the gathered neighbours [rows, K * C_in] @ weight [K * C_in, C_out]."""
    flat_weight = weight.reshape(-1, weight.shape[2])
    out = feats.new_empty(kernel_map.num_out, weight.shape[2])
    for rows, gathered in _neighbour_blocks(feats, kernel_map):
        torch.mm(gathered, flat_weight, out=out[rows])
    return out


def kernel_weight_gradient(
    feats: torch.Tensor, grad_out: torch.Tensor, kernel_map: KernelMap, kernel_volume: int
) -> torch.Tensor:
    """Gradient [K, C_in, C_out] of ``sum(grad_out * convolve(feats, W, kernel_map))`` wrt ``W``."""
    if uses_implicit_gemm(kernel_map, feats.shape[1]):
        grad_weight = feats.new_zeros(kernel_volume * feats.shape[1], grad_out.shape[1])
        for rows, gathered in _neighbour_blocks(feats, kernel_map):
            grad_weight.addmm_(gathered.t(), grad_out[rows])
        return grad_weight.view(kernel_volume, feats.shape[1], grad_out.shape[1])
    grad_weight = feats.new_zeros(kernel_volume, feats.shape[1], grad_out.shape[1])
    identity = kernel_map.identity_offset
    if identity is not None:
        torch.mm(feats.t(), grad_out, out=grad_weight[identity])
    for k, rows_in, rows_out in _listed_offsets(kernel_map):
        torch.mm(feats.index_select(0, rows_in).t(), grad_out.index_select(0, rows_out), out=grad_weight[k])
    return grad_weight


class _SparseConvolution(torch.autograd.Function):
    """Autograd of :func:`convolve`; the backward pass of features is the transposed map."""

    @staticmethod
    def forward(ctx: Any, feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kernel_map = kernel_map
        return convolve(feats, weight, kernel_map)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        feats, weight = ctx.saved_tensors
        kernel_map: KernelMap = ctx.kernel_map
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = convolve(grad_out, weight.transpose(1, 2), kernel_map.transposed())
        if ctx.needs_input_grad[1]:
            grad_weight = kernel_weight_gradient(feats, grad_out, kernel_map, weight.shape[0])
        return grad_feats, grad_weight, None


def sparse_convolution(feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """Differentiable sparse convolution of feature rows [num_in, C_in] with weight [K, C_in, C_out]."""
    return _SparseConvolution.apply(feats.contiguous(), weight, kernel_map)


class SparseConv3d(nn.Module):
    """3-D sparse convolution on a :class:`SparseTensor`, MinkowskiEngine-compatible (weights and sites).

    ``weight`` [kernel_size^3, in, out] in ME kernel order; ``bias`` [1, out] or None. A transposed
    convolution with ``stride > 1`` needs the ``target`` tensor whose sites it fills.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        bias: bool = False,
        transposed: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("out_channels", out_channels),
                            ("kernel_size", kernel_size), ("stride", stride)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SparseTensorError(f"{name} must be a positive int, got {value!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.stride = stride
        self.transposed = transposed
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(1, out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """ME's default initialisation: uniform in +-1/sqrt(fan), fan = channels feeding one output x kernel volume."""
        fan = (self.out_channels if self.transposed else self.in_channels) * self.weight.shape[0]
        bound = 1.0 / math.sqrt(fan)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any, **kwargs: Any) -> None:
        """Accept ME's names and layouts: ``kernel`` for ``weight``, a kernel-size-1 weight [in, out], a bias [out]."""
        if prefix + "kernel" in state_dict and prefix + "weight" not in state_dict:
            state_dict[prefix + "weight"] = state_dict.pop(prefix + "kernel")
        weight = state_dict.get(prefix + "weight")
        if weight is not None and weight.ndim == 2 and self.weight.shape[0] == 1:
            state_dict[prefix + "weight"] = weight.unsqueeze(0)
        bias = state_dict.get(prefix + "bias")
        if bias is not None and bias.ndim == 1:
            state_dict[prefix + "bias"] = bias.unsqueeze(0)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"bias={self.bias is not None}, transposed={self.transposed}"
        )

    def _check_input(self, x: SparseTensor) -> None:
        if not isinstance(x, SparseTensor):
            raise SparseTensorError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.feats.shape[1] != self.in_channels:
            raise SparseTensorError(
                f"{type(self).__name__} expects {self.in_channels} input channels, got {x.feats.shape[1]}"
            )
        if x.feats.dtype != self.weight.dtype or x.feats.device != self.weight.device:
            raise SparseTensorError(
                f"features are {x.feats.dtype} on {x.device} but the weight is {self.weight.dtype} on {self.weight.device}"
            )

    def _output_sites(self, x: SparseTensor, target: SparseTensor | None) -> tuple[torch.Tensor, int]:
        """Output coordinates and tensor stride."""
        if self.transposed:
            if x.stride % self.stride:
                raise SparseTensorError(
                    f"transposed stride {self.stride} cannot undo input tensor stride {x.stride}"
                )
            out_stride = x.stride // self.stride
        else:
            out_stride = x.stride * self.stride
        if target is None:
            if self.transposed and self.stride > 1:
                raise SparseTensorError(
                    "a transposed convolution with stride > 1 needs target= (the tensor whose sites it fills)"
                )
            coords = x.coords if self.stride == 1 else x.cache.strided_coords(x.coords, out_stride)
            return coords, out_stride
        if not isinstance(target, SparseTensor):
            raise SparseTensorError(f"target must be a SparseTensor, got {type(target).__name__}")
        if target.stride != out_stride:
            raise SparseTensorError(
                f"target has tensor stride {target.stride}, but this convolution (stride {self.stride}"
                f"{', transposed' if self.transposed else ''}) maps tensor stride {x.stride} to {out_stride}"
            )
        if target.device != x.device:
            raise SparseTensorError(f"target on {target.device} but input on {x.device}")
        return target.coords, out_stride

    def _pointwise(self, feats: torch.Tensor) -> torch.Tensor:
        """A kernel-size-1 convolution onto the input's own sites: one (biased) GEMM, no kernel map."""
        if self.bias is None:
            return torch.mm(feats, self.weight[0])
        return torch.addmm(self.bias, feats, self.weight[0])

    def forward(self, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        """Convolve ``x``; output on ``target``'s sites when given (required for strided transposed)."""
        self._check_input(x)
        out_coords, out_stride = self._output_sites(x, target)
        if self.kernel_size == 1 and out_coords is x.coords:
            return SparseTensor.derived(out_coords, self._pointwise(x.feats), out_stride, x.cache)
        if self.transposed:
            kernel_map = x.cache.kernel_map(out_coords, x.coords, self.kernel_size, out_stride).transposed()
        else:
            kernel_map = x.cache.kernel_map(x.coords, out_coords, self.kernel_size, x.stride)
        feats = sparse_convolution(x.feats, self.weight, kernel_map)
        if self.bias is not None:
            feats = feats + self.bias
        return SparseTensor.derived(out_coords, feats, out_stride, x.cache)
