"""Depth-wise conditional execution: gated residual blocks, binarised gates, sub-batched skipping.

The paper's layer path (Sec. 3.3, eq. layer_interp, Algorithm 1 line 13), one function per operator:

- :func:`gated_residual`: ``h' = h + alpha (F(h) - h)``, soft ``alpha`` in training;
- :func:`bin_gate`: ``g_t = BinGate(p_lay)``, which layers run at inference (threshold, optional
  budget caps);
- :func:`run_gated_blocks`: the backbone's blocks under per-sample gates. With hard gates the
  *active samples are gathered into a sub-batch*, the block runs on them only and the results are
  scattered back; inactive samples never enter the block (nothing is computed for them).

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.layer_skip import bin_gate
    >>> bin_gate(torch.tensor([[0.9, 0.2, 0.7, 0.6]])).tolist()
    [[True, False, True, True]]
    >>> bin_gate(torch.tensor([[0.9, 0.2, 0.7, 0.6]]), max_skip=0).tolist()  # never skip
    [[True, True, True, True]]
    >>> bin_gate(torch.tensor([[0.9, 0.2, 0.7, 0.6]]), num_skip=2).tolist()  # exactly 2 skipped
    [[True, False, True, False]]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ac2vla_rl.models.rope import RopeAngles

__all__ = ["bin_gate", "gated_residual", "run_gated_blocks"]


def gated_residual(h: torch.Tensor, f_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Eq. layer_interp: ``h + alpha (F(h) - h)``; ``alpha`` ``[B]`` broadcasts over tokens."""
    a = alpha.to(h.dtype).reshape(-1, *([1] * (h.dim() - 1)))
    return h + a * (f_h - h)


def bin_gate(
    probs: torch.Tensor,
    threshold: float = 0.5,
    *,
    max_skip: int | None = None,
    num_skip: int | None = None,
) -> torch.Tensor:
    """``BinGate``: which layers run, from the execution probabilities ``probs`` ``[B, L]``.

    A layer runs when its probability is ``>= threshold``. ``max_skip`` caps the layers skipped
    per sample (the most probable of the skipped ones run again); ``num_skip`` instead forces
    exactly that many skipped, the least probable (a fixed budget, as for an untrained router).

    Returns:
        bool ``[B, L]``, True for the layers to run.
    """
    n_layers = probs.shape[-1]
    if num_skip is not None:
        if not 0 <= num_skip < n_layers:
            raise ValueError(f"num_skip must be in [0, {n_layers - 1}], got {num_skip}")
        if num_skip == 0:
            return torch.ones_like(probs, dtype=torch.bool)
        low = probs.topk(num_skip, dim=-1, largest=False).indices
        return torch.ones_like(probs, dtype=torch.bool).scatter_(-1, low, False)
    run = probs >= threshold
    if max_skip is not None:
        if max_skip < 0:
            raise ValueError(f"max_skip must be >= 0, got {max_skip}")
        keep = n_layers - min(int(max_skip), n_layers)
        if keep > 0:
            top = probs.topk(keep, dim=-1).indices
            run = run | torch.zeros_like(run).scatter_(-1, top, True)
    return run


def _select(angles: RopeAngles, idx: torch.Tensor, batch: int) -> RopeAngles:
    return angles if angles.cos.shape[0] != batch else angles.index(idx)


def run_gated_blocks(
    blocks: Sequence[nn.Module],
    h: torch.Tensor,
    angles: RopeAngles,
    key_padding_mask: torch.Tensor | None,
    gates: torch.Tensor | None,
    *,
    soft: bool = False,
) -> torch.Tensor:
    """Run ``blocks`` on ``h`` ``[B, S, d]`` under per-sample layer gates ``[B, L]``.

    Args:
        blocks: the transformer blocks (``block(h, angles, mask)``, batch-independent).
        h: hidden states.
        angles: RoPE angles (``[B, ...]`` per sample, or ``[1, ...]`` shared).
        key_padding_mask: bool ``[B, S]`` or None.
        gates: bool ``[B, L]`` (hard: run or bypass), float ``alpha`` ``[B, L]`` with
            ``soft=True`` (:func:`gated_residual`), or None (every layer, every sample).

    Keyword Args:
        soft: interpret ``gates`` as soft ``alpha`` (training); every sample runs every block.

    With hard gates, layer ``l`` runs on the sub-batch ``h[idx]`` of its active samples
    (``idx = gates[:, l].nonzero()``) and the result is scattered back; a layer no sample runs
    is not called. Sample ``b``'s result equals running it alone with its own gates.
    """
    b = h.shape[0]
    if gates is not None and gates.shape != (b, len(blocks)):
        raise ValueError(f"gates of shape {tuple(gates.shape)}; expected ({b}, {len(blocks)})")
    for layer, block in enumerate(blocks):
        if gates is None:
            h = block(h, angles, key_padding_mask)
            continue
        g = gates[:, layer]
        if soft:
            h = gated_residual(h, block(h, angles, key_padding_mask), g)
            continue
        if bool(g.all()):
            h = block(h, angles, key_padding_mask)
            continue
        idx = g.nonzero().reshape(-1)
        if idx.numel() == 0:
            continue
        kpm = None if key_padding_mask is None else key_padding_mask[idx]
        h = h.index_copy(0, idx, block(h[idx], _select(angles, idx, b), kpm))
    return h
