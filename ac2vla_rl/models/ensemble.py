"""CogACT-style adaptive ensembling of overlapping action chunks (optional, one env).

At control step ``t`` every stored chunk predicted at ``s`` with ``t - s < H + 1`` has a
prediction ``a_s[t - s]`` for ``t``; they are averaged with weights ``exp(alpha * cos(a_t, a_s))``,
the cosine similarity to the newest prediction ``a_t`` (CogACT, "adaptive action ensemble").

Limits: one environment (a plain Python deque, no batch dimension); the caller must
:meth:`AdaptiveEnsembler.reset` it at episode boundaries.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import AdaptiveEnsembler
    >>> ens = AdaptiveEnsembler(chunk_len=4, alpha=0.1)
    >>> ens.update(torch.ones(4, 7)).tolist() == [1.0] * 7
    True
    >>> ens.update(torch.zeros(4, 7) + 3).shape
    torch.Size([7])
"""

from __future__ import annotations

from collections import deque

import torch
import torch.nn.functional as F

__all__ = ["AdaptiveEnsembler"]


class AdaptiveEnsembler:
    """Averages the current step's predictions from the last ``chunk_len`` chunks.

    Args:
        chunk_len: actions per chunk (``H + 1``); chunks older than that have no prediction.
        alpha: similarity temperature (CogACT uses 0.1); 0 gives a plain mean.
    """

    def __init__(self, chunk_len: int = 16, alpha: float = 0.1):
        self.chunk_len = int(chunk_len)
        self.alpha = float(alpha)
        self._chunks: deque[torch.Tensor] = deque(maxlen=self.chunk_len)

    def reset(self) -> None:
        """Forget all chunks (call at every episode start)."""
        self._chunks.clear()

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """Store ``chunk`` ``[H+1, A]`` predicted now and return the ensembled action ``[A]``."""
        if chunk.dim() != 2:
            raise ValueError(
                f"AdaptiveEnsembler handles one env: chunk must be [H+1, A], got {tuple(chunk.shape)}"
            )
        self._chunks.append(chunk.detach())
        n = len(self._chunks)
        # the chunk stored i steps ago (i = n - 1 - j) predicts the current step at index i
        preds = torch.stack([c[n - 1 - j] for j, c in enumerate(self._chunks)])  # old -> new
        newest = preds[-1]
        sim = F.cosine_similarity(preds, newest[None], dim=-1)
        weights = torch.softmax(self.alpha * sim, dim=0)
        return (weights[:, None] * preds).sum(0)
