"""Depth-wise conditional execution: gated residual blocks, binarised gates, sub-batched skipping.

The paper's layer path (Sec. 3.3, eq. layer_interp, Algorithm 1 line 13), one function per operator:

- :func:`gated_residual`: ``h' = h + alpha (F(h) - h)``, soft ``alpha`` in training;
- :func:`bin_gate`: ``g_t = BinGate(p_lay)``, which layers run at inference (threshold, optional
  budget caps);
- the backbone's blocks under per-sample gates run in the one executor,
  :func:`~ac2vla_rl.models.executor.run_gated_blocks`: with hard gates the *active samples are
  gathered into a sub-batch*, the block runs on them only and the results are scattered back;
  inactive samples never enter the block (nothing is computed for them).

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

import torch

__all__ = ["bin_gate", "gated_residual"]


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
