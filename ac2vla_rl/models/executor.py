"""The one executor: the backbone over the blocks a step executes.

Every way this toolkit runs a backbone is a call to :func:`run_backbone` (or, for a bare list
of blocks, :func:`run_gated_blocks`): the dense teacher, the routed step's compacted and
layer-gated backbone (Algorithm 1, lines 13-16), late pruning (``RoutingConfig.prune_after``),
FastV-style pruning from the cognition token's score row, the compiled fused graph (a fixed
set of executed layers), and the distillation student's relaxations (soft layer gates, key
weights). The backbone is reached only through the
:class:`~ac2vla_rl.models.routable.RoutableBackbone` interface (``rope``, ``blocks``,
``run_block``, ``readout``), so a backbone we did not write (a Hugging Face Llama,
:mod:`ac2vla_rl.models.hf_llama`) runs here unchanged.

What "skipped" means here: a layer a sample does not execute is not called for that sample
(the others run it as a sub-batch); a layer no sample executes is not called at all; a pruned
token is not in the sequence.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> from ac2vla_rl.models.executor import run_backbone
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2)
    >>> vla = DenseVLA(cfg)
    >>> V = torch.randn(2, cfg.n_vision, 32); E, m = vla.embed_text(torch.tensor([[0], [1]]))
    >>> tokens, positions, kpm = vla.assemble(V, E, m, torch.zeros(2, 9))
    >>> gates = torch.tensor([[True, False, True], [True, True, True]])
    >>> run = run_backbone(vla.backbone, tokens, positions, kpm, layers=gates)
    >>> run.z.shape
    torch.Size([2, 32])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import torch

from ac2vla_rl.models.compaction import cell_key_bias, cell_sizes, compact_hidden, fastv_keep
from ac2vla_rl.models.layer_skip import gated_residual

if TYPE_CHECKING:
    from ac2vla_rl.models.routable import RoutableBackbone

__all__ = ["BackboneRun", "Prune", "run_backbone", "run_gated_blocks", "sequence_lengths"]


class Prune(NamedTuple):
    """A compaction in the middle of the backbone: layers ``at`` and later run on the kept
    vision tokens (and every other token) only, each keeping its RoPE coordinate.

    ``token_mask`` bool ``[B, N_v]``: the kept vision tokens (the same count per row), or None
    to choose ``keep`` (a share or a count) by the cognition token's attention in layer
    ``at - 1`` (FastV: one extra ``1 x S`` score row, not a second pass). ``cells``: the
    proportional attention bias after the compaction
    (:func:`~ac2vla_rl.models.compaction.cell_key_bias`)."""

    at: int
    token_mask: torch.Tensor | None = None
    keep: float | int | None = None
    cells: bool = False
    n_vision: int | None = None


class BackboneRun(NamedTuple):
    """What :func:`run_backbone` returns: ``z`` ``[B, d]`` (the readout of the last token),
    ``n_tokens`` ``[B]`` the tokens in each sample's sequence (``[B, 2]``, before and after a
    :class:`Prune`), and for a score-row pruning the keep mask ``[B, N_v]`` it chose and the
    scores ``[B, N_v]`` (normalised to a maximum of 1); None otherwise."""

    z: torch.Tensor
    n_tokens: torch.Tensor
    token_mask: torch.Tensor | None = None
    scores: torch.Tensor | None = None


def sequence_lengths(h: torch.Tensor, key_mask: torch.Tensor | None) -> torch.Tensor:
    """The tokens in each sample's sequence ``[B]``: ``h``'s length, or the unpadded count."""
    if key_mask is None:
        return torch.full((h.shape[0],), h.shape[1], device=h.device)
    return key_mask.sum(-1)


def _select(angles: Any, idx: torch.Tensor, batch: int) -> Any:
    """The position encoding of the sub-batch ``idx`` (shared ``[1, ...]`` angles as they are)."""
    return angles if angles.cos.shape[0] != batch else angles.index(idx)


def _run_layer(
    block: Callable[..., torch.Tensor],
    h: torch.Tensor,
    angles: Any,
    mask: torch.Tensor | None,
    gate: torch.Tensor | None,
    soft: bool,
) -> torch.Tensor:
    """One block under a per-sample gate ``[B]`` (None: every sample runs it): soft ``alpha``
    (:func:`~ac2vla_rl.models.layer_skip.gated_residual`), or hard: the active samples run it
    as a sub-batch, and a block no sample runs is not called."""
    if gate is None:
        return block(h, angles, mask)
    if soft:
        return gated_residual(h, block(h, angles, mask), gate)
    if bool(gate.all()):
        return block(h, angles, mask)
    idx = gate.nonzero().reshape(-1)
    if idx.numel() == 0:
        return h
    sub = None if mask is None else mask[idx]
    return h.index_copy(0, idx, block(h[idx], _select(angles, idx, h.shape[0]), sub))


def run_gated_blocks(
    blocks: Sequence[Callable[..., torch.Tensor]],
    h: torch.Tensor,
    angles: Any,
    key_padding_mask: torch.Tensor | None,
    gates: torch.Tensor | None,
    *,
    soft: bool = False,
) -> torch.Tensor:
    """Run ``blocks`` on ``h`` ``[B, S, d]`` under per-sample layer gates ``[B, L]``.

    Args:
        blocks: the transformer blocks (``block(h, angles, mask)``, batch-independent).
        h: hidden states.
        angles: the position encoding (``[B, ...]`` per sample, or ``[1, ...]`` shared).
        key_padding_mask: bool ``[B, S]``, a float attention bias, or None.
        gates: bool ``[B, L]`` (hard: run or bypass), float ``alpha`` ``[B, L]`` with
            ``soft=True`` (:func:`~ac2vla_rl.models.layer_skip.gated_residual`), or None
            (every layer, every sample).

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
        h = _run_layer(
            block, h, angles, key_padding_mask, None if gates is None else gates[:, layer], soft
        )
    return h


def _keyweighted(
    backbone: RoutableBackbone,
    h: torch.Tensor,
    angles: Any,
    key_mask: torch.Tensor | None,
    alpha: torch.Tensor | None,
    key_weights: torch.Tensor,
    weights_from: int,
) -> torch.Tensor:
    """Every layer with key-weighted attention (``key_weights`` ``[B, S]``, from layer
    ``weights_from`` on; before it the key mask alone) and soft layer gates ``alpha``."""
    m_all = torch.ones(h.shape[:2], device=h.device, dtype=h.dtype)
    if key_mask is not None:
        m_all = m_all * key_mask.to(m_all.dtype)
    for layer in range(backbone.n_layers):
        m = m_all if layer < weights_from else key_weights
        f = backbone.run_block(layer, h, angles, None, key_weights=m)
        h = f if alpha is None else gated_residual(h, f, alpha[:, layer])
    return h


def _cell_bias(
    h: torch.Tensor, keep: torch.Tensor, idx: torch.Tensor, kpm: torch.Tensor | None
) -> torch.Tensor:
    """The proportional attention bias of a compacted hidden sequence (its kept vision tokens
    first, ``idx`` their original indices), with the padding masked."""
    k = int(keep[0].sum())
    bias = torch.zeros(h.shape[:2], device=h.device, dtype=h.dtype)
    bias[:, :k] = cell_key_bias(cell_sizes(keep).gather(1, idx[:, :k]).to(h.dtype))
    return bias if kpm is None else bias.masked_fill(~kpm, float("-inf"))


def _pruned(
    backbone: RoutableBackbone,
    blocks: Sequence[Callable[..., torch.Tensor]],
    h: torch.Tensor,
    angles: Any,
    kpm: torch.Tensor | None,
    gates: torch.Tensor | None,
    prune: Prune,
) -> BackboneRun:
    """The layers before ``prune.at`` on the full sequence, ``Compact`` of the hidden states,
    then the others (:class:`Prune`)."""
    p, keep, scores = prune.at, prune.token_mask, None
    first = None if gates is None else gates[:, :p]
    if keep is None:  # FastV: rank by the last token's attention in layer p - 1
        if gates is not None:
            raise ValueError("a score-row pruning runs every layer (layer gates given)")
        n_v = prune.n_vision
        h = run_gated_blocks(blocks[: p - 1], h, angles, kpm, None)
        h, attn = backbone.run_block(p - 1, h, angles, kpm, last_scores=True)
        keep = fastv_keep(attn, n_v, prune.keep)
        scores = attn[:, :n_v] / attn[:, :n_v].amax(-1, keepdim=True).clamp_min(1e-12)
    else:
        h = run_gated_blocks(blocks[:p], h, angles, kpm, first)
    n_full = sequence_lengths(h, kpm)
    h, angles, kpm, idx = compact_hidden(h, keep, angles, kpm)
    attn_mask = _cell_bias(h, keep, idx, kpm) if prune.cells else kpm
    later = None if gates is None else gates[:, p:]
    h = run_gated_blocks(blocks[p:], h, angles, attn_mask, later)
    n_tokens = torch.stack((n_full, sequence_lengths(h, kpm)), dim=-1)
    if scores is not None:
        return BackboneRun(backbone.readout(h), n_tokens, keep, scores)
    return BackboneRun(backbone.readout(h), n_tokens)


def run_backbone(
    backbone: RoutableBackbone,
    tokens: torch.Tensor,
    positions: torch.Tensor,
    key_mask: torch.Tensor | None = None,
    *,
    layers: torch.Tensor | Sequence[int] | None = None,
    soft: bool = False,
    attn_mask: torch.Tensor | None = None,
    key_weights: torch.Tensor | None = None,
    weights_from: int = 0,
    prune: Prune | None = None,
    blocks: Sequence[Callable[..., torch.Tensor]] | None = None,
    timer: Any = None,
) -> BackboneRun:
    """Run ``backbone`` on an assembled sequence and read out ``z`` (module docstring).

    Args:
        backbone: a :class:`~ac2vla_rl.models.routable.RoutableBackbone`.
        tokens: ``[B, S, d]``, with the readout (cognition) token last.
        positions: integer positions ``[B, S]`` or ``[S]`` (RoPE-consistent: a compacted
            sequence keeps its tokens' original positions).
        key_mask: bool ``[B, S]``, True for the tokens that may be attended to (None: all).

    Keyword Args:
        layers: per-sample gates ``[B, L]`` (bool: run or bypass; float ``alpha`` with
            ``soft``), or the executed layer indices (a tuple: the others are not called), or
            None (every layer).
        soft: ``layers`` are soft ``alpha`` gates (training).
        attn_mask: replaces ``key_mask`` in the attention (e.g. with a float bias).
        key_weights: float ``[B, S]`` multiplying each key's softmax weight (the
            distillation student's relaxed pruning; differentiable), from layer
            ``weights_from`` on.
        prune: a compaction between two layers (:class:`Prune`).
        blocks: the block callables to run (the backbone's, or compiled ones).
        timer: a :class:`~ac2vla_rl.models.stage_timer.StageTimer` (laps "compaction" after
            the position encoding and "gated blocks" after the blocks).
    """
    angles = backbone.rope(positions, tokens.dtype)
    if timer is not None:
        timer.lap("compaction")
    blocks = backbone.blocks if blocks is None else blocks
    gates = layers if isinstance(layers, torch.Tensor) else None
    if layers is not None and gates is None:  # the executed set: the others are not called
        blocks = [blocks[layer] for layer in layers]
    if key_weights is not None:
        h = _keyweighted(backbone, tokens, angles, key_mask, gates, key_weights, weights_from)
        return BackboneRun(backbone.readout(h), sequence_lengths(h, key_mask))
    if prune is not None:
        return _pruned(backbone, blocks, tokens, angles, key_mask, gates, prune)
    mask = key_mask if attn_mask is None else attn_mask
    h = run_gated_blocks(blocks, tokens, angles, mask, gates, soft=soft)
    out = BackboneRun(backbone.readout(h), sequence_lengths(h, key_mask))
    if timer is not None:
        timer.lap("gated blocks")
    return out
