"""CogACT-style adaptive ensembling of overlapping action chunks, batched over envs.

At control step ``t`` every stored chunk predicted at ``s`` with ``t - s < H + 1`` has a
prediction ``a_s[t - s]`` for ``t``; they are averaged with weights ``exp(alpha * cos(a_t, a_s))``,
normalised (a softmax), where ``cos`` is the cosine similarity to the newest prediction ``a_t``
(CogACT, "adaptive action ensemble").

Each env of a batch keeps its own history; :meth:`AdaptiveEnsembler.reset` forgets all of it or
only the envs of a mask (the policies pass their ``is_init`` / ``step_count == 0`` rows, so
episodes never mix).

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import AdaptiveEnsembler
    >>> ens = AdaptiveEnsembler(chunk_len=4, alpha=0.1)
    >>> ens.update(torch.ones(4, 7)).tolist() == [1.0] * 7
    True
    >>> ens.update(torch.zeros(4, 7) + 3).shape
    torch.Size([7])
    >>> batched = AdaptiveEnsembler(chunk_len=4)
    >>> batched.update(torch.zeros(2, 4, 7)).shape  # two envs
    torch.Size([2, 7])
    >>> batched.reset(torch.tensor([True, False]))  # env 0 starts a new episode
"""

from __future__ import annotations

import torch

__all__ = ["AdaptiveEnsembler"]


class AdaptiveEnsembler:
    """Averages the current step's predictions from the last ``chunk_len`` chunks of each env.

    Args:
        chunk_len: actions per chunk (``H + 1``); chunks older than that have no prediction.
        alpha: similarity temperature (CogACT uses 0.1); 0 gives a plain mean.

    :meth:`update` takes the chunk each env predicted this step, ``[B, H+1, A]`` (or ``[H+1, A]``
    for one env), stores it and returns the ensembled action ``[B, A]`` (or ``[A]``). The batch
    size is fixed by the first update after a full :meth:`reset`.
    """

    def __init__(self, chunk_len: int = 16, alpha: float = 0.1):
        if chunk_len < 1:
            raise ValueError(f"chunk_len must be >= 1, got {chunk_len}")
        self.chunk_len = int(chunk_len)
        self.alpha = float(alpha)
        self._chunks: torch.Tensor | None = None  # [B, K, K, A]; slot j: predicted j steps ago
        self._valid: torch.Tensor | None = None  # [B, K] bool

    @property
    def batch_size(self) -> int | None:
        """The number of envs held (None before the first update or after a full reset)."""
        return None if self._chunks is None else self._chunks.shape[0]

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget every env's chunks (``mask`` None), or those of the envs where ``mask`` [B]
        is True (call at every episode start)."""
        if mask is None or self._valid is None:
            self._chunks = self._valid = None
            return
        mask = mask.reshape(-1).to(self._valid.device)
        if mask.shape[0] != self._valid.shape[0]:
            raise ValueError(
                f"reset mask of {mask.shape[0]} envs; the ensembler holds {self._valid.shape[0]}"
            )
        self._valid &= ~mask.bool()[:, None]

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """Store ``chunk`` ``[B, H+1, A]`` (or ``[H+1, A]``) predicted now and return the
        ensembled action ``[B, A]`` (or ``[A]``)."""
        single = chunk.dim() == 2
        if single:
            chunk = chunk[None]
        if chunk.dim() != 3 or chunk.shape[1] != self.chunk_len:
            raise ValueError(
                f"chunk must be [B, {self.chunk_len}, A] or [{self.chunk_len}, A], "
                f"got {tuple(chunk.shape if not single else chunk.shape[1:])}"
            )
        chunk = chunk.detach()
        b, k, a = chunk.shape
        if self._chunks is None:
            self._chunks = chunk.new_zeros(b, k, k, a)
            self._valid = torch.zeros(b, k, dtype=torch.bool, device=chunk.device)
        elif self._chunks.shape[0] != b:
            raise ValueError(
                f"a batch of {b} envs; the ensembler holds {self._chunks.shape[0]} "
                "(reset() it for another batch)"
            )
        self._chunks = torch.roll(self._chunks, 1, dims=1)
        self._valid = torch.roll(self._valid, 1, dims=1)
        self._chunks[:, 0] = chunk
        self._valid[:, 0] = True
        slots = torch.arange(k, device=chunk.device)
        # the chunk stored j steps ago predicts the current step at its index j; oldest first
        preds = self._chunks[:, slots, slots].flip(1)  # [B, K, A]
        valid = self._valid.flip(1)
        sim = torch.nn.functional.cosine_similarity(preds, chunk[:, None, 0], dim=-1)
        logits = (self.alpha * sim).masked_fill(~valid, float("-inf"))
        weights = torch.softmax(logits, dim=1)
        out = (weights[..., None] * preds).sum(1)
        return out[0] if single else out
