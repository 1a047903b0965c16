"""Pre-LN attention blocks of AG-Pose's keypoint detector and NOCS head (``model/Net_modules.py``).

- :class:`MultiheadAttention`: a drop-in for ``nn.MultiheadAttention(d, h, batch_first=True)``
  (same parameter names and shapes: ``in_proj_weight`` (3d, d) packing ``[W_q; W_k; W_v]``,
  ``in_proj_bias``, ``out_proj``; same initialisation) that computes the attention with
  :func:`torch.nn.functional.scaled_dot_product_attention`. It returns no attention map (AG-Pose
  discards them) and, unlike ``nn.MultiheadAttention`` under ``no_grad``, never takes a fused
  inference path that FLOP counters cannot see.
- :class:`CrossSelfAttnBlock` (AG-Pose ``AttnBlock``): ``q += MHA(LN(q), K=V=F)``;
  ``q += MHA(LN(q))``; ``q += FFN(LN(q))`` — keys/values get no norm and no positional encoding.
- :class:`SelfAttnBlock` (AG-Pose ``SelfAttnBlock``): ``q += MHA(LN(q))``; ``q += FFN(LN(q))``.
- :class:`AttnLayer` / :class:`SelfAttnLayer`: stacks of those blocks under ``attn_blocks``.

The FFN is ``Linear(d, dim_ffn) -> ReLU -> Dropout -> Linear(dim_ffn, d)``, held as
``ffn.0`` / ``ffn.3`` exactly as in AG-Pose, so checkpoint keys carry over unchanged. No final
LayerNorm follows a stack.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "AttnLayer",
    "CrossSelfAttnBlock",
    "MultiheadAttention",
    "SelfAttnBlock",
    "SelfAttnLayer",
]


class MultiheadAttention(nn.Module):
    """Batch-first multi-head attention with ``nn.MultiheadAttention``'s parameters, via SDPA.

    Args:
        embed_dim: Model width ``d`` (queries, keys and values all have it).
        num_heads: Heads; ``embed_dim`` must be divisible by it.
        dropout: Attention-weight dropout, active in training mode only.
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialise as ``nn.MultiheadAttention`` does (xavier-uniform packed projection)."""
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: Tensor) -> Tensor:
        batch, length, _ = x.shape
        return x.view(batch, length, self.num_heads, -1).transpose(1, 2)

    def forward(self, query: Tensor, key: Tensor, value: Tensor) -> Tensor:
        """Attend from ``query`` (B, L, d) over ``key`` / ``value`` (B, S, d); returns (B, L, d).

        Passing the same tensor as ``query``, ``key`` and ``value`` (self-attention) or as
        ``key`` and ``value`` (cross-attention) fuses the projections into one matmul.
        """
        d = self.embed_dim
        w, b = self.in_proj_weight, self.in_proj_bias
        if query is key and key is value:
            q, k, v = F.linear(query, w, b).chunk(3, dim=-1)
        elif key is value:
            q = F.linear(query, w[:d], b[:d])
            k, v = F.linear(key, w[d:], b[d:]).chunk(2, dim=-1)
        else:
            q = F.linear(query, w[:d], b[:d])
            k = F.linear(key, w[d : 2 * d], b[d : 2 * d])
            v = F.linear(value, w[2 * d :], b[2 * d :])
        out = F.scaled_dot_product_attention(
            self._heads(q),
            self._heads(k),
            self._heads(v),
            dropout_p=self.dropout if self.training else 0.0,
        )
        batch, _, length, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(batch, length, d))


def _ffn(d_model: int, dim_ffn: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_model, dim_ffn), nn.ReLU(), nn.Dropout(dropout), nn.Linear(dim_ffn, d_model)
    )


class CrossSelfAttnBlock(nn.Module):
    """Pre-LN cross-attention, self-attention and FFN on queries (AG-Pose ``AttnBlock``).

    Args:
        d_model: Width of queries and attended features.
        num_heads: Attention heads.
        dim_ffn: Hidden width of the FFN.
        dropout: Dropout on attention weights, residual branches and inside the FFN.
    """

    def __init__(
        self, d_model: int = 256, num_heads: int = 4, dim_ffn: int = 256, dropout: float = 0.0
    ) -> None:
        super().__init__()
        self.multihead_attn = MultiheadAttention(d_model, num_heads, dropout)
        self.self_attn = MultiheadAttention(d_model, num_heads, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)
        self.ffn = _ffn(d_model, dim_ffn, dropout)

    def forward(self, query: Tensor, features: Tensor) -> Tensor:
        """Update queries (B, L, d) from features (B, S, d); returns (B, L, d)."""
        q = self.norm1(query)
        query = query + self.dropout1(self.multihead_attn(q, features, features))
        q = self.norm2(query)
        query = query + self.dropout2(self.self_attn(q, q, q))
        return query + self.dropout3(self.ffn(self.norm3(query)))


class SelfAttnBlock(nn.Module):
    """Pre-LN self-attention and FFN (AG-Pose ``SelfAttnBlock``).

    Args:
        d_model: Token width.
        num_heads: Attention heads.
        dim_ffn: Hidden width of the FFN.
        dropout: Dropout on attention weights, residual branches and inside the FFN.
    """

    def __init__(
        self, d_model: int = 256, num_heads: int = 4, dim_ffn: int = 256, dropout: float = 0.0
    ) -> None:
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, num_heads, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.ffn = _ffn(d_model, dim_ffn, dropout)

    def forward(self, tokens: Tensor) -> Tensor:
        """Update tokens (B, L, d); returns (B, L, d)."""
        t = self.norm1(tokens)
        tokens = tokens + self.dropout1(self.self_attn(t, t, t))
        return tokens + self.dropout2(self.ffn(self.norm2(tokens)))


class AttnLayer(nn.Module):
    """A stack of :class:`CrossSelfAttnBlock` under ``attn_blocks`` (AG-Pose ``AttnLayer``).

    Args:
        num_blocks: Blocks in the stack.
        d_model: Width.
        num_heads: Attention heads.
        dim_ffn: FFN hidden width.
        dropout: Dropout of every block.
    """

    def __init__(
        self,
        num_blocks: int,
        d_model: int = 256,
        num_heads: int = 4,
        dim_ffn: int = 256,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.attn_blocks = nn.ModuleList(
            CrossSelfAttnBlock(d_model, num_heads, dim_ffn, dropout) for _ in range(num_blocks)
        )

    def forward(self, query: Tensor, features: Tensor) -> Tensor:
        """Update queries (B, L, d) from features (B, S, d), block after block."""
        for block in self.attn_blocks:
            query = block(query, features)
        return query


class SelfAttnLayer(nn.Module):
    """A stack of :class:`SelfAttnBlock` under ``attn_blocks`` (AG-Pose ``SelfAttnLayer``).

    Args:
        num_blocks: Blocks in the stack.
        d_model: Width.
        num_heads: Attention heads.
        dim_ffn: FFN hidden width.
        dropout: Dropout of every block.
    """

    def __init__(
        self,
        num_blocks: int,
        d_model: int = 256,
        num_heads: int = 4,
        dim_ffn: int = 256,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.attn_blocks = nn.ModuleList(
            SelfAttnBlock(d_model, num_heads, dim_ffn, dropout) for _ in range(num_blocks)
        )

    def forward(self, tokens: Tensor) -> Tensor:
        """Update tokens (B, L, d), block after block."""
        for block in self.attn_blocks:
            tokens = block(tokens)
        return tokens
