"""1-D rotary position embeddings (RoPE) with explicit integer positions per token.

Positions are passed explicitly, per sample and per token (``[B, S]``), so that a compacted
sequence can keep its *original* coordinates (the paper's RoPE alignment, eqs. rope_patch and
rope_text): kept patch ``j`` with original index ``pi_j`` sits at ``1 + pi_j`` and text token
``n`` at ``1 + N_v_orig + n`` however many patches were dropped.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.rope import apply_rope, default_positions, rope_angles
    >>> pos = default_positions(4, 2)  # 4 patches, 2 text tokens, proprio, cognition
    >>> pos.tolist()
    [1, 2, 3, 4, 5, 6, 7, 8]
    >>> angles = rope_angles(pos[None], head_dim=8)
    >>> q = torch.randn(1, 2, 8, 8)  # [B, heads, S, head_dim]
    >>> apply_rope(q, angles).shape
    torch.Size([1, 2, 8, 8])
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["RopeAngles", "apply_rope", "default_positions", "rope_angles"]


class RopeAngles(NamedTuple):
    """Precomputed ``cos``/``sin`` of the rotation angles, each ``[B, 1, S, head_dim // 2]``.

    Computed once per forward pass and shared by every block. :meth:`index` selects a sub-batch
    (``angles.index(idx)``), so a block can run on the active samples only.
    """

    cos: torch.Tensor
    sin: torch.Tensor

    def index(self, idx: torch.Tensor | slice) -> RopeAngles:
        """The angles of the samples ``idx`` (a bool mask, integer indices or a slice)."""
        return RopeAngles(self.cos[idx], self.sin[idx])


def rope_angles(
    positions: torch.Tensor,
    head_dim: int,
    base: float = 10000.0,
    dtype: torch.dtype = torch.float32,
) -> RopeAngles:
    """Rotation angles ``theta_{s,k} = pos_s * base^(-2k / head_dim)`` as ``cos``/``sin``.

    Args:
        positions: integer (or float) positions ``[B, S]`` (or ``[S]``, broadcast over the batch).
        head_dim: attention head size (even).
        base: RoPE frequency base.
        dtype: dtype of the returned tables.

    Returns:
        :class:`RopeAngles` with ``cos``/``sin`` of shape ``[B, 1, S, head_dim // 2]`` (``B = 1``
        for 1-D positions), ready to broadcast over heads.
    """
    if head_dim % 2:
        raise ValueError(f"RoPE needs an even head_dim, got {head_dim}")
    if positions.dim() == 1:
        positions = positions[None]
    inv_freq = base ** (
        -torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float64) / head_dim
    )
    theta = positions.to(torch.float64)[..., None] * inv_freq  # [B, S, head_dim/2]
    theta = theta[:, None]  # [B, 1, S, head_dim/2]
    return RopeAngles(theta.cos().to(dtype), theta.sin().to(dtype))


def apply_rope(x: torch.Tensor, angles: RopeAngles) -> torch.Tensor:
    """Rotate ``x`` ``[B, H, S, head_dim]`` by ``angles`` (the "rotate-half" pairing).

    Dimension ``k`` is paired with ``k + head_dim / 2``. With ``q`` and ``k`` both rotated, the
    score ``<R(p_i) q, R(p_j) k>`` depends on the positions only through ``p_i - p_j``.
    """
    half = x.shape[-1] // 2
    x1, x2 = x[..., :half], x[..., half:]
    cos, sin = angles.cos, angles.sin
    return torch.cat((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1)


def default_positions(
    n_vision: int,
    n_text: int,
    n_extra: int = 2,
    *,
    n_vision_orig: int | None = None,
    patch_index: torch.Tensor | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Positions of the sequence ``[vision, text, proprio, cognition]``.

    ``pos_patch_i = 1 + pi_i`` (``pi_i = i`` for the dense sequence), ``pos_text_n =
    1 + N_v_orig + n``, then the ``n_extra`` trailing tokens (proprio, cognition) continue after
    the text: ``1 + N_v_orig + n_text + m``.

    Args:
        n_vision: number of vision tokens in the sequence (kept tokens when compacted).
        n_text: number of text token slots (padded length).
        n_extra: number of tokens after the text (proprio and cognition: 2).

    Keyword Args:
        n_vision_orig: the original patch count ``N_v_orig`` (defaults to ``n_vision``).
        patch_index: original patch indices ``pi`` of the kept tokens, ``[n_vision]`` or
            ``[B, n_vision]`` (defaults to ``arange(n_vision)``).
        device: device of the result.

    Returns:
        int64 positions, ``[S]`` (or ``[B, S]`` when ``patch_index`` is batched).

    Examples:
        >>> import torch
        >>> default_positions(2, 1, n_vision_orig=4, patch_index=torch.tensor([1, 3])).tolist()
        [2, 4, 5, 6, 7]
    """
    n_orig = n_vision if n_vision_orig is None else int(n_vision_orig)
    if patch_index is None:
        patch_index = torch.arange(n_vision, device=device)
    patch_index = patch_index.to(device=device, dtype=torch.int64)
    if patch_index.shape[-1] != n_vision:
        raise ValueError(
            f"patch_index has {patch_index.shape[-1]} entries for {n_vision} vision tokens"
        )
    rest = 1 + n_orig + torch.arange(n_text + n_extra, device=patch_index.device)
    if patch_index.dim() == 2:
        rest = rest.expand(patch_index.shape[0], -1)
    return torch.cat((1 + patch_index, rest), dim=-1)
