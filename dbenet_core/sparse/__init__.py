"""MinkowskiEngine-compatible sparse convolution in plain PyTorch (CPU and CUDA from the same code).

Semantics and the places in ME's source where they were confirmed: :mod:`dbenet_core.sparse.conv`.
"""

from dbenet_core.sparse.conv import SparseConv3d
from dbenet_core.sparse.errors import SparseTensorError
from dbenet_core.sparse.kernel_map import KernelMap, KernelMapCache
from dbenet_core.sparse.nn import SparseBatchNorm, SparseReLU, cat
from dbenet_core.sparse.tensor import SparseTensor, quantize

__all__ = [
    "KernelMap",
    "KernelMapCache",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseReLU",
    "SparseTensor",
    "SparseTensorError",
    "cat",
    "quantize",
]
