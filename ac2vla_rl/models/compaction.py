"""Vision-token pruning: soft scaling in training, hard compaction with RoPE alignment at inference.

The paper's token path (Sec. 3.3, Algorithm 1 lines 13-15), one function per operator:

- :func:`soft_token_scale` (eq. soft_token_scale): ``e'_i = p_i e_i``, the differentiable
  relaxation used in training;
- :func:`topk_mask`: the keep mask ``m_t = TopKMask(p_topk)`` (the ``k`` highest scores, at
  least one token);
- :func:`compact` (eq. compact): the kept tokens as a *physically shorter* sequence, the map
  ``pi`` from each kept token to its original patch index, and ``N_v_orig``;
- :func:`rope_align` (eqs. rope_patch, rope_text): positions ``1 + pi_j`` for the kept patches
  and ``1 + N_v_orig + n`` for the text (then proprio and cognition), so a kept token sits at
  the same rotary coordinate as in the dense sequence.

An addition to the paper, off unless ``RoutingConfig(token_weighting="cells")``:

- :func:`cell_sizes` and :func:`cell_key_bias`: proportional attention (as in ToMe). Each kept
  patch stands for the dropped patches nearest to it on the patch grid (its Voronoi cell), and
  its attention key counts that many times (``+ log(cell size)`` on its attention logits), so the
  vision tokens keep the share of attention they had in the dense sequence. The dropped
  tokens are still not computed: the bias is one add per key.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.compaction import compact, rope_align, topk_mask
    >>> scores = torch.tensor([[0.9, 0.1, 0.8, 0.2]])
    >>> mask = topk_mask(scores, 0.5)
    >>> mask.tolist()
    [[True, False, True, False]]
    >>> out = compact(torch.arange(4.0).reshape(1, 4, 1), mask)
    >>> out.tokens[..., 0].tolist(), out.index.tolist(), out.n_orig
    ([[0.0, 2.0]], [[0, 2]], 4)
    >>> rope_align(out.index, out.n_orig, n_text=1).tolist()  # patches 1+pi, text 1+N_v+n, ...
    [[1, 3, 5, 6, 7]]
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ac2vla_rl.models.rope import RopeAngles, default_positions

__all__ = [
    "fastv_keep",
    "Compacted",
    "cell_key_bias",
    "cell_sizes",
    "compact",
    "compact_hidden",
    "keep_count",
    "rope_align",
    "soft_token_scale",
    "topk_mask",
]


class Compacted(NamedTuple):
    """What :func:`compact` returns.

    ``tokens`` ``[B, N', d]``: the kept tokens in their original order; ``index`` int64
    ``[B, N']``: ``pi``, each kept token's original patch index; ``n_orig``: ``N_v_orig``;
    ``valid`` bool ``[B, N']`` or None: when samples keep different counts, the shorter ones are
    padded at the end and ``valid`` marks real tokens (None when every sample keeps ``N'``).
    """

    tokens: torch.Tensor
    index: torch.Tensor
    n_orig: int
    valid: torch.Tensor | None


def soft_token_scale(tokens: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Eq. soft_token_scale: ``e'_{t,i} = p_{t,i} e_{t,i}`` (``tokens`` ``[B, N, d]``, ``scores`` ``[B, N]``)."""
    if scores.shape != tokens.shape[:-1]:
        raise ValueError(
            f"scores of shape {tuple(scores.shape)} do not match tokens {tuple(tokens.shape)}"
        )
    return tokens * scores[..., None].to(tokens.dtype)


def keep_count(n_tokens: int, keep: float | int, min_keep: int = 1) -> int:
    """Tokens kept out of ``n_tokens``: ``ceil(keep * n_tokens)`` for a ratio in ``(0, 1]``, or an
    int count; clamped to ``[min_keep, n_tokens]``."""
    if isinstance(keep, bool) or not isinstance(keep, int | float):
        raise TypeError(f"keep must be a ratio in (0, 1] or an int count, got {keep!r}")
    if isinstance(keep, float):
        if not 0.0 < keep <= 1.0:
            raise ValueError(f"keep ratio must be in (0, 1], got {keep}")
        k = math.ceil(keep * n_tokens - 1e-9)
    else:
        if keep < 1:
            raise ValueError(f"keep count must be >= 1, got {keep}")
        k = keep
    return max(min(int(min_keep), n_tokens), min(k, n_tokens))


def topk_mask(scores: torch.Tensor, keep: float | int, min_keep: int = 1) -> torch.Tensor:
    """``TopKMask``: True for the :func:`keep_count` highest scores of each row (at least one).

    Args:
        scores: keep scores ``[B, N]``.
        keep: a ratio in ``(0, 1]`` (``ceil(keep * N)`` tokens) or an int count.
        min_keep: never keep fewer (the paper keeps at least one token).

    Returns:
        bool ``[B, N]``, the same count in every row.
    """
    k = keep_count(scores.shape[-1], keep, min_keep)
    if k == scores.shape[-1]:
        return torch.ones_like(scores, dtype=torch.bool)
    idx = scores.topk(k, dim=-1).indices
    return torch.zeros_like(scores, dtype=torch.bool).scatter_(-1, idx, True)


def compact(tokens: torch.Tensor, mask: torch.Tensor, min_keep: int = 1) -> Compacted:
    """Eq. compact: ``(V~, pi) = Compact(V, m)``, the kept tokens as a shorter sequence.

    Args:
        tokens: ``[B, N, d]``.
        mask: bool keep mask ``[B, N]``. A row keeping fewer than ``min_keep`` tokens raises
            ``ValueError`` (:func:`topk_mask` never produces one).
        min_keep: the least number of tokens a row may keep.

    Returns:
        :class:`Compacted`. Rows with equal counts (the :func:`topk_mask` case) are gathered
        without padding; otherwise rows are padded to the longest and ``valid`` marks real tokens
        (the padding repeats index 0 and must be masked out of attention).
    """
    if mask.shape != tokens.shape[:-1] or mask.dtype != torch.bool:
        raise ValueError(
            f"mask must be bool of shape {tuple(tokens.shape[:-1])}, got {mask.dtype} "
            f"{tuple(mask.shape)}"
        )
    b, n, d = tokens.shape
    counts = mask.sum(-1)
    if bool((counts < min_keep).any()):
        raise ValueError(
            f"every sample must keep at least {min_keep} token(s); counts {counts.tolist()}"
        )
    n_keep = int(counts.max())
    # stable sort puts kept indices first, in their original order
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)[:, :n_keep]
    valid = None
    if bool((counts != n_keep).any()):
        valid = torch.arange(n_keep, device=mask.device)[None] < counts[:, None]
        order = torch.where(valid, order, torch.zeros_like(order))
    kept = tokens.gather(1, order[..., None].expand(b, n_keep, d))
    return Compacted(kept, order, n, valid)


def compact_topk(
    tokens: torch.Tensor, scores: torch.Tensor, keep: float | int, min_keep: int = 1
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``TopKMask`` and ``Compact`` in one, without host synchronisation (what compiled code
    runs): the :func:`keep_count` highest-scoring tokens of each row, in their original order.

    The same as ``compact(tokens, topk_mask(scores, keep))``, whose checks and padding need
    the counts on the host. Returns ``(kept [B, k, d], index pi [B, k], mask [B, N])``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.compaction import compact_topk
        >>> kept, index, mask = compact_topk(torch.arange(4.0)[None, :, None],
        ...                                  torch.tensor([[0.1, 0.9, 0.2, 0.8]]), 2)
        >>> index.tolist(), kept[..., 0].tolist()
        ([[1, 3]], [[1.0, 3.0]])
    """
    b, n, d = tokens.shape
    k = keep_count(n, keep, min_keep)
    index = scores.topk(k, dim=-1).indices.sort(dim=-1).values  # pi, in original order
    mask = torch.zeros(b, n, dtype=torch.bool, device=tokens.device).scatter_(-1, index, True)
    return tokens.gather(1, index[..., None].expand(b, k, d)), index, mask


def fastv_keep(attention: torch.Tensor, n_vision: int, keep: float | int) -> torch.Tensor:
    """FastV-style ranking: keep mask ``[B, n_vision]`` of the vision tokens the last token
    attends to most (``attention`` ``[B, S]``, vision tokens first; :func:`topk_mask`).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.compaction import fastv_keep
        >>> fastv_keep(torch.tensor([[0.1, 0.5, 0.2, 0.2]]), 3, 1).tolist()
        [[False, True, False]]
    """
    return topk_mask(attention[:, :n_vision], keep)


def compact_hidden(
    h: torch.Tensor, keep: torch.Tensor, angles: RopeAngles, kpm: torch.Tensor | None
) -> tuple[torch.Tensor, RopeAngles, torch.Tensor | None, torch.Tensor]:
    """:func:`compact` in the middle of the backbone: the hidden states ``h`` ``[B, S, d]`` keep
    the vision tokens ``keep`` marks (bool ``[B, N_v]``, the first ``N_v`` positions, the same
    count per row) and every other token, with their RoPE ``angles`` (``[B, ...]`` or shared
    ``[1, ...]``) and key-padding mask ``kpm`` gathered with them: each kept token keeps the
    rotary coordinate it had in the dense sequence (the alignment of eqs. rope_patch and
    rope_text). Returns ``(h', angles', kpm', index [B, S'])``."""
    b, s = h.shape[:2]
    rest = torch.ones(b, s - keep.shape[1], dtype=torch.bool, device=h.device)
    packed = compact(h, torch.cat((keep, rest), dim=1))
    idx = packed.index
    cos, sin = angles.cos, angles.sin
    if cos.shape[0] != b:
        cos, sin = cos.expand(b, -1, -1, -1), sin.expand(b, -1, -1, -1)
    gather = idx[:, None, :, None].expand(-1, 1, -1, cos.shape[-1])
    angles = RopeAngles(cos.gather(2, gather), sin.gather(2, gather))
    return packed.tokens, angles, None if kpm is None else kpm.gather(1, idx), idx


def rope_align(index: torch.Tensor, n_orig: int, n_text: int, n_extra: int = 2) -> torch.Tensor:
    """Eqs. rope_patch / rope_text: positions of ``[kept patches, text, proprio, cognition]``.

    ``pos_patch_j = 1 + pi_j``; ``pos_text_n = 1 + N_v_orig + n``; the ``n_extra`` trailing tokens
    continue after the text. ``index`` ``[B, N']`` (or ``[N']``) is :func:`compact`'s ``pi``.

    Returns:
        int64 ``[B, N' + n_text + n_extra]`` (``[S]`` for 1-D ``index``).
    """
    return default_positions(
        index.shape[-1],
        n_text,
        n_extra,
        n_vision_orig=n_orig,
        patch_index=index,
        device=index.device,
    )


_GRID_DIST: dict[tuple[int, str], torch.Tensor] = {}


def _grid_distances(grid: int, device: torch.device) -> torch.Tensor:
    key = (grid, str(device))
    if key not in _GRID_DIST:
        r, c = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
        pts = torch.stack((r, c), -1).reshape(-1, 2).float()
        # squared distance, plus a tiny index term: ties go to the lower patch index
        d = ((pts[:, None] - pts[None]) ** 2).sum(-1) + torch.arange(grid * grid) * 1e-4
        _GRID_DIST[key] = d.to(device)
    return _GRID_DIST[key]


def cell_sizes(mask: torch.Tensor) -> torch.Tensor:
    """How many patches each kept patch stands for: ``[B, N]`` float, for a kept patch ``1 +``
    the dropped patches nearer to it than to any other kept patch on the square patch grid
    (ties: the lower index), 0 for a dropped patch. Each row sums to ``N``.

    Args:
        mask: bool keep mask ``[B, N]`` (:func:`topk_mask`), ``N`` a square (``grid * grid``).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.compaction import cell_sizes
        >>> mask = torch.zeros(1, 9, dtype=torch.bool); mask[0, [0, 8]] = True  # 3 x 3, ties to 0
        >>> cell_sizes(mask).tolist()
        [[6.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0]]
    """
    b, n = mask.shape
    grid = math.isqrt(n)
    if grid * grid != n:
        raise ValueError(f"cell_sizes needs a square patch grid; got {n} patches")
    if bool((~mask.any(-1)).any()):
        raise ValueError("every row of the keep mask must keep at least one patch")
    return _cell_sizes(mask, grid)


def _cell_sizes(mask: torch.Tensor, grid: int) -> torch.Tensor:
    """:func:`cell_sizes` without its checks (no host synchronisation: compiled code calls it)."""
    b, n = mask.shape
    d = _grid_distances(grid, mask.device)  # [N (patch), N (kept candidate)]
    d = d[None].masked_fill(~mask[:, None, :], float("inf"))  # [B, N, N]
    owner = d.argmin(-1)  # [B, N]: the kept patch each patch belongs to
    sizes = torch.zeros(b, n, device=mask.device)
    return sizes.scatter_add_(1, owner, torch.ones_like(sizes))


def cell_key_bias(sizes: torch.Tensor) -> torch.Tensor:
    """The additive attention-logit bias of the kept patches, ``log(cell size)`` (``[..., N']``
    from :func:`cell_sizes` gathered at the kept indices): a key with bias ``log m`` weighs as
    ``m`` copies of itself in the softmax."""
    return sizes.clamp_min(1.0).log()
