"""Feature-wise layers on sparse tensors: batch norm, ReLU and channel concatenation."""

from __future__ import annotations

import torch
from torch import nn

from dbenet_core.sparse.errors import SparseTensorError
from dbenet_core.sparse.tensor import SparseTensor


class SparseBatchNorm(nn.Module):
    """Batch norm over all sites of a sparse tensor (torch momentum semantics, as ME passes it through).

    Holds ``self.bn`` (``nn.BatchNorm1d``) so state-dict keys are ``<name>.bn.weight`` etc. like ME.
    """

    def __init__(self, num_features: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Normalise ``x.feats`` [N, C] per channel."""
        if x.feats.shape[1] != self.bn.num_features:
            raise SparseTensorError(
                f"SparseBatchNorm expects {self.bn.num_features} channels, got {x.feats.shape[1]}"
            )
        return x.replace(self.bn(x.feats))


class SparseReLU(nn.Module):
    """ReLU of the features of a sparse tensor."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``max(x.feats, 0)`` on the same sites."""
        return x.replace(torch.relu(x.feats))


def cat(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Channel concatenation ``[a.feats | b.feats]`` of two tensors on identical sites (same rows, order, stride)."""
    if not (isinstance(a, SparseTensor) and isinstance(b, SparseTensor)):
        raise SparseTensorError(f"cat expects two SparseTensors, got {type(a).__name__} and {type(b).__name__}")
    if a.stride != b.stride:
        raise SparseTensorError(f"cat of tensors with different tensor strides {a.stride} and {b.stride}")
    if not a.same_sites(b):
        raise SparseTensorError(
            f"cat of tensors on different sites ({len(a)} vs {len(b)} rows or different coordinates/order)"
        )
    return a.replace(torch.cat([a.feats, b.feats], dim=1))
