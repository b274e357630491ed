"""Cross-attention fusion of SFCN's stride-8 features with KPFCN's output (IMFNet's layout).

Module names reproduce IMFNet's ``AttentionFusion`` so that its checkpoint keys
``attention_fusion.cross_attend_blocks.{0,1}.*`` load unchanged.
"""

from __future__ import annotations

from torch import Tensor, nn


class GEGLU(nn.Module):
    """Split the last dimension into halves h, g and return h * gelu(g)."""

    def forward(self, x: Tensor) -> Tensor:
        h, g = x.chunk(2, dim=-1)
        return h * nn.functional.gelu(g)


class FeedForward(nn.Module):
    """Linear(dim -> 2 * mult * dim) -> GEGLU -> Linear(mult * dim -> dim)."""

    def __init__(self, dim: int, mult: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim * mult * 2), GEGLU(), nn.Linear(dim * mult, dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class CrossAttention(nn.Module):
    """Single-head attention of queries [N, query_dim] over a context [M, context_dim]."""

    def __init__(self, query_dim: int, context_dim: int, head_dim: int) -> None:
        super().__init__()
        self.scale = head_dim**-0.5
        self.to_q = nn.Linear(query_dim, head_dim, bias=False)
        self.to_kv = nn.Linear(context_dim, head_dim * 2, bias=False)
        self.to_out = nn.Linear(head_dim, query_dim)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        k, v = self.to_kv(context).chunk(2, dim=-1)
        attention = (self.to_q(x) @ k.T * self.scale).softmax(dim=-1)
        return self.to_out(attention @ v)


class PreNorm(nn.Module):
    """LayerNorm on the input (and on the context, when ``context_dim`` is given) before ``fn``."""

    def __init__(self, dim: int, fn: nn.Module, context_dim: int | None = None) -> None:
        super().__init__()
        self.fn = fn
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        if self.norm_context is None:
            return self.fn(self.norm(x))
        return self.fn(self.norm(x), self.norm_context(context))


class AttentionFusion(nn.Module):
    """x1 = Attn(LN(x), LN(c)) + x; x2 = FF(LN(x1)) + x1 (one cross-attention block, IMFNet depth 0)."""

    def __init__(self, query_dim: int = 256, context_dim: int = 128, head_dim: int = 128, feedforward_mult: int = 4) -> None:
        super().__init__()
        self.cross_attend_blocks = nn.ModuleList(
            [
                PreNorm(query_dim, CrossAttention(query_dim, context_dim, head_dim), context_dim=context_dim),
                PreNorm(query_dim, FeedForward(query_dim, feedforward_mult)),
            ]
        )

    def forward(self, queries: Tensor, context: Tensor) -> Tensor:
        """Fused features [N, query_dim] of one cloud: ``queries`` [N, query_dim], ``context`` [M, context_dim]."""
        attend, feed_forward = self.cross_attend_blocks
        x = attend(queries, context) + queries
        return feed_forward(x) + x
