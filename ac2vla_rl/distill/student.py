"""The student in training: the frozen teacher run under the router's gates, differentiably.

At inference the routed policy compacts the sequence to the top-k vision tokens and runs only the
layers :func:`~ac2vla_rl.models.layer_skip.bin_gate` keeps. In training the same decisions must
pass gradients back to the router, so the student runs one of these relaxations (one named
function each):

- tokens:
  - ``"scale"``: the paper's soft token scaling ``e' = p e`` on the full sequence
    (:func:`~ac2vla_rl.models.compaction.soft_token_scale`, via
    :meth:`~ac2vla_rl.models.routed.RoutedVLA.soft_z`);
  - ``"soft"``: soft attention keys: every query weighs key ``j`` by ``p_j``
    (:func:`keyweighted_attention`); ``p_j = 0`` removes token ``j`` exactly as pruning does;
  - ``"st"`` (hard in the loop): the forward runs the hard ``TopKMask`` as key weights in
    ``{0, 1}`` (numerically the compacted forward), the backward uses the soft key weights'
    gradient (:func:`straight_through`), which is informative for pruned tokens too;
- layers: ``"soft"`` (``h + alpha (F(h) - h)``, :func:`~ac2vla_rl.models.layer_skip.gated_residual`)
  or ``"st"`` (the hard ``BinGate`` in the forward, ``alpha``'s gradient in the backward).

Only the router receives gradients: the teacher is frozen (``requires_grad_(False)``) and the
router reads detached inputs.

Examples:
    >>> import torch
    >>> from ac2vla_rl.distill.student import keyweighted_z
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2,
    ...                 image_size=32, text_encoder="hashed")
    >>> teacher = DenseVLA(cfg).eval().requires_grad_(False)
    >>> px = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    >>> V = teacher.encode_vision(px); E, mask = teacher.embed_text(torch.tensor([[0], [1]]))
    >>> z = keyweighted_z(teacher, V, E, mask, torch.zeros(2, 9), torch.ones(2, 16), None)
    >>> torch.allclose(z, teacher.backbone_forward(V, E, mask, torch.zeros(2, 9)), atol=1e-5)
    True
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ac2vla_rl.models.backbone import keyweighted_attention, keyweighted_block
from ac2vla_rl.models.compaction import cell_sizes, topk_mask
from ac2vla_rl.models.executor import run_backbone
from ac2vla_rl.models.methods import routing_bin_gate
from ac2vla_rl.models.routable import RoutableVLA
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import RoutingConfig

__all__ = [
    "LAYER_RELAXATIONS",
    "TOKEN_RELAXATIONS",
    "StudentOut",
    "keyweighted_attention",
    "keyweighted_block",
    "keyweighted_z",
    "relaxed_layer_alpha",
    "relaxed_token_weights",
    "straight_through",
    "student_forward",
]

TOKEN_RELAXATIONS = ("scale", "soft", "st")
LAYER_RELAXATIONS = ("soft", "st")


def straight_through(hard: torch.Tensor, soft: torch.Tensor) -> torch.Tensor:
    """``hard`` in the forward, ``soft``'s gradient in the backward: ``hard + soft - sg(soft)``."""
    return hard.to(soft.dtype) + soft - soft.detach()


def keyweighted_z(
    teacher: RoutableVLA,
    V: torch.Tensor,
    E: torch.Tensor,
    text_mask: torch.Tensor | None,
    proprio: torch.Tensor,
    token_weights: torch.Tensor | None,
    layer_alpha: torch.Tensor | None,
    prune_after: int = 0,
) -> torch.Tensor:
    """``z`` of the full-length sequence with vision-key weights ``token_weights`` ``[B, N_v]``
    (None: all 1) and layer gates ``layer_alpha`` ``[B, L]`` (None: every layer), both
    differentiable. The first ``prune_after`` layers attend to every token (the key weights
    apply from that layer on, as ``RoutingConfig.prune_after`` prunes at inference)."""
    tokens, positions, kpm = teacher.assemble(V, E, text_mask, proprio)
    m = torch.ones(tokens.shape[:2], device=tokens.device, dtype=tokens.dtype)
    if kpm is not None:
        m = m * kpm.to(m.dtype)
    if token_weights is not None:
        n_v = V.shape[1]
        m = torch.cat((m[:, :n_v] * token_weights.to(m.dtype), m[:, n_v:]), dim=1)
    run = run_backbone(
        teacher.backbone,
        tokens,
        positions,
        kpm,
        layers=layer_alpha,
        key_weights=m,
        weights_from=prune_after,
    )
    return run.z


def relaxed_token_weights(
    scores: torch.Tensor, routing: RoutingConfig, relaxation: str
) -> torch.Tensor:
    """Vision-key weights ``[B, N_v]`` for ``"soft"`` (the scores) or ``"st"`` (the hard
    ``TopKMask`` forward, the scores' gradient backward). With
    ``routing.token_weighting == "cells"`` each kept token's weight is multiplied by its cell
    size (:func:`~ac2vla_rl.models.compaction.cell_sizes` of the top-k mask), as at inference."""
    if relaxation not in ("soft", "st"):
        raise ValueError(f"unknown token relaxation {relaxation!r}; accepted: soft, st")
    hard = topk_mask(scores.detach(), routing.keep)
    weights = scores if relaxation == "soft" else straight_through(hard, scores)
    if routing.token_weighting == "cells":
        weights = weights * torch.where(hard, cell_sizes(hard), torch.ones_like(scores))
    return weights


def relaxed_layer_alpha(
    probs: torch.Tensor, routing: RoutingConfig, relaxation: str
) -> torch.Tensor:
    """Layer gates ``alpha`` ``[B, L]`` for ``"soft"`` (the probabilities) or ``"st"`` (the hard
    ``BinGate`` forward with the routing's threshold and budget, the probabilities' gradient
    backward)."""
    if relaxation == "soft":
        return probs
    if relaxation == "st":
        return straight_through(routing_bin_gate(probs.detach(), routing), probs)
    raise ValueError(f"unknown layer relaxation {relaxation!r}; accepted: {LAYER_RELAXATIONS}")


class StudentOut(NamedTuple):
    """The student's training forward: ``z`` ``[B, d]`` and the router's gates (``p_cache``
    ``[B, 1]``, ``token_scores`` ``[B, N_v]``, ``layer_probs`` ``[B, L]``; None for an axis that
    is off), and the token budget gate's ``p_full`` ``[B, 1]`` (None without that head)."""

    z: torch.Tensor
    p_cache: torch.Tensor | None
    token_scores: torch.Tensor | None
    layer_probs: torch.Tensor | None
    p_full: torch.Tensor | None = None


def student_forward(
    routed: RoutedVLA,
    pixels: torch.Tensor,
    proprio: torch.Tensor,
    task_id: torch.Tensor,
    prev_action: torch.Tensor,
    step_count: torch.Tensor,
    cue: torch.Tensor,
    *,
    token_relaxation: str = "st",
    layer_relaxation: str = "st",
) -> StudentOut:
    """The router's gates for a batch of frames and the backbone's ``z`` under their relaxation
    (module docstring); ``cue`` ``[B, C]`` is the cache cue recorded in closed loop."""
    if token_relaxation not in TOKEN_RELAXATIONS:
        raise ValueError(
            f"unknown token relaxation {token_relaxation!r}; accepted: {TOKEN_RELAXATIONS}"
        )
    if layer_relaxation not in LAYER_RELAXATIONS:
        raise ValueError(
            f"unknown layer relaxation {layer_relaxation!r}; accepted: {LAYER_RELAXATIONS}"
        )
    if routed.router is None:
        raise ValueError(f"method {routed.method!r} has no router to train")
    t = routed.teacher
    with torch.no_grad():
        V = t.encode_vision(pixels)
        E, text_mask = t.embed_text(task_id)
    out = routed.route(V, E, text_mask, prev_action, step_count, cue)
    alpha = None
    if out.layer_probs is not None:
        alpha = relaxed_layer_alpha(out.layer_probs, routed.routing, layer_relaxation)
    if token_relaxation == "scale":
        if routed.routing.prune_after:
            raise ValueError(
                "token relaxation 'scale' scales the tokens before the backbone and cannot "
                "prune after a layer (routing.prune_after > 0): use 'st' or 'soft'"
            )
        z = routed.soft_z(V, E, text_mask, proprio, out.token_scores, alpha)
    else:
        weights = None
        if out.token_scores is not None:
            weights = relaxed_token_weights(out.token_scores, routed.routing, token_relaxation)
        z = keyweighted_z(t, V, E, text_mask, proprio, weights, alpha, routed.routing.prune_after)
    return StudentOut(z, out.p_cache, out.token_scores, out.layer_probs, out.p_full)
