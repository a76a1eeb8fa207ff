"""The backbone: pre-norm transformer blocks with RoPE and ``scaled_dot_product_attention``.

Each :class:`Block` is its own module and its own call, pure and batch-independent: sample ``b``
of ``Block(h, angles, mask)`` depends only on ``h[b]``, ``angles[b]`` and ``mask[b]``, so a router
can gate a layer per sample (``h + alpha * (F(h) - h)``) or run a sub-batch through it
(``block(h[idx], angles.index(idx), mask[idx])``). Not ``nn.TransformerEncoder``: its fused
fast path is invisible to ``FlopCounterMode``.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import Backbone, VLAConfig
    >>> from ac2vla_rl.models.rope import default_positions
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2)
    >>> bb = Backbone(cfg)
    >>> h = bb(torch.randn(3, 10, 32), default_positions(6, 2))
    >>> h.shape
    torch.Size([3, 10, 32])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.executor import run_gated_blocks
from ac2vla_rl.models.flops import backbone_layer_flops
from ac2vla_rl.models.rope import RopeAngles, apply_rope, rope_angles

__all__ = ["Attention", "Backbone", "Block", "MLP", "keyweighted_attention", "keyweighted_block"]


class Attention(nn.Module):
    """Multi-head self-attention with RoPE on ``q``/``k`` and an optional key-padding mask."""

    def __init__(self, d: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,
        angles: RopeAngles | None,
        mask: torch.Tensor | None = None,
        *,
        last_scores: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """``x`` ``[B, S, d]`` -> ``[B, S, d]``; with ``last_scores`` also the last query's
        attention weights ``[B, S]`` (mean over heads), from one extra ``1 x S`` score row per
        head (FastV's ranking signal), not a second attention pass."""
        b, s, d = x.shape
        q, k, v = self.qkv(x).view(b, s, 3, self.n_heads, d // self.n_heads).unbind(2)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # [B, H, S, Dh]
        if angles is not None:
            q, k = apply_rope(q, angles), apply_rope(k, angles)
        attn_mask = None if mask is None else mask[:, None, None, :]
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        out = self.proj(y.transpose(1, 2).reshape(b, s, d))
        if not last_scores:
            return out
        scores = (q[:, :, -1:] @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])  # [B, H, 1, S]
        if attn_mask is not None:
            scores = scores.masked_fill(~attn_mask, float("-inf"))
        return out, scores.softmax(-1).mean(1)[:, 0]


class MLP(nn.Module):
    """``Linear(d, r d) -> GELU -> Linear(r d, d)``."""

    def __init__(self, d: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.fc = nn.Linear(d, hidden)
        self.out = nn.Linear(hidden, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.out(F.gelu(self.fc(x))))


class Block(nn.Module):
    """Pre-norm block: ``h + Attn(LN(h))`` then ``h + MLP(LN(h))``.

    ``forward(h, positions, mask)``: ``h`` ``[B, S, d]``; ``positions`` integer ``[B, S]`` /
    ``[S]`` or precomputed :class:`~ac2vla_rl.models.rope.RopeAngles` (the backbone computes
    them once for all blocks); ``mask`` bool ``[B, S]``, True for tokens that may be attended to
    (``None``: all).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.backbone import Block
        >>> blk = Block(16, 2)
        >>> blk(torch.randn(2, 5, 16), torch.arange(5)).shape
        torch.Size([2, 5, 16])
    """

    def __init__(
        self,
        d: int,
        n_heads: int,
        mlp_ratio: int = 4,
        dropout: float = 0.0,
        rope_base: float = 10000.0,
    ):
        super().__init__()
        self.head_dim = d // n_heads
        self.rope_base = rope_base
        self.ln1 = nn.LayerNorm(d)
        self.attn = Attention(d, n_heads, dropout)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = MLP(d, mlp_ratio * d, dropout)

    def forward(
        self,
        h: torch.Tensor,
        positions: torch.Tensor | RopeAngles | None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        angles = positions
        if isinstance(positions, torch.Tensor):
            angles = rope_angles(positions, self.head_dim, self.rope_base, h.dtype)
        h = h + self.attn(self.ln1(h), angles, mask)
        return h + self.mlp(self.ln2(h))


def keyweighted_attention(
    attn: Attention, x: torch.Tensor, angles: RopeAngles | None, key_weights: torch.Tensor
) -> torch.Tensor:
    """:class:`Attention` with per-sample key weights ``m`` ``[B, S]`` in ``[0, 1]``: every query
    weighs key ``j``'s softmax term by ``m_j`` (``w_ij = m_j e^{s_ij} / sum_k m_k e^{s_ik}``).
    With ``m`` in ``{0, 1}`` this is the key-padding-masked attention (pruning the tokens with
    ``m_j = 0``), and it is differentiable in ``m`` (also at ``m_j = 0``)."""
    b, s, d = x.shape
    q, k, v = attn.qkv(x).view(b, s, 3, attn.n_heads, d // attn.n_heads).unbind(2)
    q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # [B, H, S, Dh]
    if angles is not None:
        q, k = apply_rope(q, angles), apply_rope(k, angles)
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
    m = key_weights.to(scores.dtype)[:, None, None, :]
    e = torch.exp(scores - scores.amax(-1, keepdim=True).detach()) * m
    w = e / e.sum(-1, keepdim=True).clamp_min(1e-30)
    return attn.proj((w @ v).transpose(1, 2).reshape(b, s, d))


def keyweighted_block(
    block: Block, h: torch.Tensor, angles: RopeAngles | None, key_weights: torch.Tensor
) -> torch.Tensor:
    """One pre-norm :class:`Block` with :func:`keyweighted_attention`."""
    h = h + keyweighted_attention(block.attn, block.ln1(h), angles, key_weights)
    return h + block.mlp(block.ln2(h))


class Backbone(nn.Module):
    """``L`` :class:`Block` s and a final LayerNorm.

    ``forward(tokens, positions, key_padding_mask=None)`` returns the final-norm hidden states
    ``[B, S, d]``. It implements :class:`~ac2vla_rl.models.routable.RoutableBackbone`: the
    blocks are in ``self.blocks`` (an ``nn.ModuleList``), :meth:`rope` gives the shared angles,
    :meth:`run_block` runs one block (with key weights or the last token's score row),
    :meth:`readout` is ``z = ln_f(h[:, -1])`` and :meth:`block_flops` the analytic cost of a
    block; :func:`~ac2vla_rl.models.executor.run_backbone` runs them.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import Backbone, VLAConfig
        >>> bb = Backbone(VLAConfig(d_model=16, n_heads=2, n_layers=3))
        >>> len(bb.blocks), bb(torch.randn(1, 4, 16), torch.arange(4)).shape
        (3, torch.Size([1, 4, 16]))
    """

    def __init__(self, config: VLAConfig):
        super().__init__()
        self.config = config
        self.blocks = nn.ModuleList(
            Block(
                config.d_model, config.n_heads, config.mlp_ratio, config.dropout, config.rope_base
            )
            for _ in range(config.n_layers)
        )
        self.ln_f = nn.LayerNorm(config.d_model)

    def rope(self, positions: torch.Tensor, dtype: torch.dtype = torch.float32) -> RopeAngles:
        """RoPE angles for ``positions`` ``[B, S]`` or ``[S]``, shared by all blocks."""
        return rope_angles(positions, self.config.head_dim, self.config.rope_base, dtype)

    @property
    def n_layers(self) -> int:
        """The number of blocks ``L``."""
        return len(self.blocks)

    def run_block(
        self,
        layer: int,
        h: torch.Tensor,
        angles: RopeAngles,
        mask: torch.Tensor | None,
        *,
        key_weights: torch.Tensor | None = None,
        last_scores: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Block ``layer`` on ``h``: plain (``block(h, angles, mask)``), with key weights
        ``[B, S]`` instead of the mask (:func:`keyweighted_block`), or also returning the last
        token's attention ``[B, S]`` (head mean; one extra ``1 x S`` score row per head)."""
        block = self.blocks[layer]
        if key_weights is not None:
            return keyweighted_block(block, h, angles, key_weights)
        if not last_scores:
            return block(h, angles, mask)
        a, scores = block.attn(block.ln1(h), angles, mask, last_scores=True)
        h = h + a
        return h + block.mlp(block.ln2(h)), scores

    def readout(self, h: torch.Tensor) -> torch.Tensor:
        """``z = ln_f(h[:, -1])``: the final-norm hidden state of the last (cognition) token."""
        return self.ln_f(h[:, -1])

    def block_flops(self, n_tokens: torch.Tensor) -> torch.Tensor:
        """One block's analytic FLOPs on one sample of ``n_tokens`` tokens (float64 ``[B]``)."""
        cfg = self.config
        return backbone_layer_flops(n_tokens.double(), cfg.d_model, cfg.mlp_ratio)

    def forward(
        self,
        tokens: torch.Tensor,
        positions: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        angles = self.rope(positions, tokens.dtype)
        return self.ln_f(run_gated_blocks(self.blocks, tokens, angles, key_padding_mask, None))
