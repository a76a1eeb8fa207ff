"""Routing methods: who supplies the gates of Algorithm 1, through one small interface.

:meth:`~ac2vla_rl.models.routed.RoutedVLA.step` is Algorithm 1 alone; what differs between the
AC² router and the baselines lives here, one :class:`GateSource` per method
(:func:`gate_source` picks it by name):

- :meth:`GateSource.key_norm`: the ``||Delta a||`` that goes into the cache key;
- :meth:`GateSource.gates`: ``p_cache``, token keep scores and layer probabilities (each None
  when the method has no such gate);
- :meth:`GateSource.token_mask` and :meth:`GateSource.layer_mask`: the hard decisions for the
  samples that run the backbone;
- :meth:`GateSource.backbone`: ``z`` and the backbone's counted FLOPs for those samples (the
  compacted, layer-gated backbone by default).

The methods:

- :class:`RouterGates` (``"ac2"``, ``"visual-only"``): the action-prior router's gates (its cue
  built from the cache state), ``TopKMask`` and ``BinGate``;
- :class:`FastVGates` (``"fastv-style"``): no router; after ``fastv_layer`` full layers keep the
  vision tokens the cognition (last) token attends to most, for the remaining layers;
- :class:`SimilarityCacheGates` (``"visual-similarity-cache"``): always request, with a key from
  the pooled vision features alone (no action cue: the delta bin is always 0);
- :class:`StaticDropGates` (``"static-layer-drop"``): the same layers skipped at every step;
- :class:`ChunkStrideGates` (``"chunk-stride"``): no gates; the dense teacher plans every
  ``stride`` steps and its chunk runs open loop in between
  (:mod:`ac2vla_rl.models.chunk_stride`).

Examples:
    >>> from ac2vla_rl.models.methods import gate_source
    >>> type(gate_source("fastv-style")).__name__, gate_source("ac2").uses_router
    ('FastVGates', True)
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import torch

from ac2vla_rl.models.cache import CacheLookup, CacheState, quantize_delta_norm
from ac2vla_rl.models.compaction import fastv_keep, topk_mask
from ac2vla_rl.models.executor import Prune, run_backbone
from ac2vla_rl.models.flops import fastv_backbone_flops
from ac2vla_rl.models.layer_skip import bin_gate
from ac2vla_rl.models.routable import RoutableBackbone, RoutableVLA
from ac2vla_rl.models.router import cache_cue, no_plan_cue, plan_cue
from ac2vla_rl.models.routing import RoutingConfig

__all__ = [
    "BackboneOut",
    "ChunkStrideGates",
    "FastVGates",
    "GateSource",
    "Gates",
    "RouterGates",
    "SimilarityCacheGates",
    "StaticDropGates",
    "block_with_last_attention",
    "fastv_keep",
    "gate_source",
    "routing_bin_gate",
]


class RoutedVLA(Protocol):
    """What a gate source reads of the routed model
    (:class:`~ac2vla_rl.models.routed.RoutedVLA`; a protocol here, so that this module does
    not import the one that imports it)."""

    teacher: RoutableVLA
    routing: RoutingConfig
    router_config: Any
    axes: tuple[str, ...]
    static_layer_mask: torch.Tensor

    @property
    def config(self) -> Any: ...

    def route(self, *args: Any) -> Any: ...

    def backbone_z(self, *args: Any) -> tuple[torch.Tensor, torch.Tensor]: ...


class Gates(NamedTuple):
    """A step's gates (``B`` samples): ``p_cache`` ``[B, 1]``, ``token_scores`` ``[B, N_v]``,
    ``layer_probs`` ``[B, L]``; None where the method has no such gate. ``cue`` ``[B, C]`` is
    the cache cue the router read (None without a router). ``p_full`` ``[B, 1]``: the token
    budget gate's probability (None without that head)."""

    p_cache: torch.Tensor | None = None
    token_scores: torch.Tensor | None = None
    layer_probs: torch.Tensor | None = None
    cue: torch.Tensor | None = None
    p_full: torch.Tensor | None = None


class BackboneOut(NamedTuple):
    """The backbone's result for the samples that ran it: ``z`` ``[M, d]``, the backbone FLOPs
    ``[M]`` (float64), and, for a method that decides its tokens inside the backbone, the keep
    mask ``[M, N_v]`` and scores ``[M, N_v]`` it used (None otherwise)."""

    z: torch.Tensor
    flops: torch.Tensor
    token_mask: torch.Tensor | None = None
    token_scores: torch.Tensor | None = None


class GateSource:
    """One method's gates for :meth:`~ac2vla_rl.models.routed.RoutedVLA.step` (module
    docstring). The defaults: no gates, no masks, the compacted layer-gated backbone."""

    #: the gates come from the learned router (``RoutedVLA.router``)
    uses_router = False
    #: the masks are TopKMask on the token scores and BinGate on the layer probabilities, so a
    #: compiled step may run lines 12-16 as one graph (``RoutedVLA._fused_backbone``)
    fusable = False

    def key_norm(self, delta_norm: torch.Tensor) -> torch.Tensor:
        """The ``||Delta a||`` ``[B, 1]`` in the cache key (the action context by default)."""
        return delta_norm

    def gates(
        self,
        routed: RoutedVLA,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        *,
        prev_action: torch.Tensor,
        step_count: torch.Tensor,
        delta_norm: torch.Tensor,
        lookup: CacheLookup | None,
        cache: CacheState | None,
    ) -> Gates:
        """This step's gates for all ``B`` samples (none by default)."""
        return Gates()

    def token_mask(self, routed: RoutedVLA, scores: torch.Tensor | None) -> torch.Tensor | None:
        """The keep mask ``[M, N_v]`` of the samples that run the backbone (None: all kept)."""
        return None

    def layer_mask(
        self, routed: RoutedVLA, probs: torch.Tensor | None, n: int
    ) -> torch.Tensor | None:
        """The execution mask ``[n, L]`` of the ``n`` samples that run the backbone (None: all
        layers)."""
        return None

    def backbone(
        self,
        routed: RoutedVLA,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_mask: torch.Tensor | None,
        layer_mask: torch.Tensor | None,
    ) -> BackboneOut:
        """``z`` and FLOPs of the compacted (``token_mask``), layer-gated (``layer_mask``)
        backbone."""
        z, n_tok = routed.backbone_z(V, E, text_mask, proprio, token_mask, layer_mask)
        cfg, t = routed.config, routed.teacher
        if n_tok.dim() == 2:  # pruned after routing.prune_after layers: tokens before, after
            p = routed.routing.prune_after
            first = p if layer_mask is None else layer_mask[:, :p].sum(-1)
            later = cfg.n_layers - p if layer_mask is None else layer_mask[:, p:].sum(-1)
            flops = t.backbone_flops(n_tok[:, 0], first)
            return BackboneOut(z, flops + t.backbone_flops(n_tok[:, 1], later))
        runs = cfg.n_layers if layer_mask is None else layer_mask.sum(-1)
        return BackboneOut(z, t.backbone_flops(n_tok, runs))


class RouterGates(GateSource):
    """The action-prior router (``"ac2"``; ``"visual-only"`` is the same router without its
    action-context inputs): gates from the router, ``TopKMask`` on its token scores and
    ``BinGate`` on its layer probabilities."""

    uses_router = True
    fusable = True

    def gates(self, routed, V, E, text_mask, *, prev_action, step_count, delta_norm, lookup, cache):
        rc = routed.router_config
        if lookup is None:  # no cache axis: the cue holds the delta bin alone
            q = quantize_delta_norm(delta_norm.reshape(-1), rc.delta_bins, rc.delta_max_norm)
            cue = cache_cue(q, rc.delta_bins, None, None, None, None, None)
        else:
            cue = cache_cue(
                lookup.key[:, 0],
                rc.delta_bins,
                cache.valid,
                cache.age,
                cache.hits,
                cache.requests,
                lookup.hit,
            )
        if rc.plan_cue:  # the plan's age and the scene's change since (reuse="latest")
            cue = torch.cat((cue, _plan_cue_of(lookup, routed.config.chunk_len, cue)), dim=-1)
        out = routed.route(V, E, text_mask, prev_action, step_count, cue)
        return Gates(out.p_cache, out.token_scores, out.layer_probs, cue, out.p_full)

    def token_mask(self, routed, scores):
        return topk_mask(scores, routed.routing.keep)

    def layer_mask(self, routed, probs, n):
        return routing_bin_gate(probs, routed.routing)


def _plan_cue_of(lookup: CacheLookup | None, chunk_len: int, like: torch.Tensor) -> torch.Tensor:
    """:func:`plan_cue` of a step's lookup (no plan available without a cache axis, or with a
    key lookup that measures no change)."""
    if lookup is None or lookup.change is None:
        return no_plan_cue(like.shape[0], chunk_len, like.device)
    return plan_cue(lookup.lag, lookup.hit, lookup.change, chunk_len)


def routing_bin_gate(probs: torch.Tensor, routing: RoutingConfig) -> torch.Tensor:
    """``BinGate`` with the routing's threshold and layer budget (``max_layers_skipped``,
    ``num_layers_skipped``): the execution mask ``[B, L]`` of layer probabilities ``[B, L]``."""
    return bin_gate(
        probs,
        routing.layer_threshold,
        max_skip=routing.max_layers_skipped,
        num_skip=routing.num_layers_skipped,
    )


def block_with_last_attention(
    backbone: RoutableBackbone,
    layer: int,
    h: torch.Tensor,
    angles: Any,
    key_padding_mask: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Block ``layer``'s forward, also returning the last token's attention ``[B, S]`` (head
    mean): ``backbone.run_block(..., last_scores=True)``, the same computation as the plain
    block plus one extra ``1 x S`` score row per head, not a second pass."""
    return backbone.run_block(layer, h, angles, key_padding_mask, last_scores=True)


class FastVGates(GateSource):
    """FastV-style token pruning (no router): the tokens are chosen inside the backbone."""

    def backbone(self, routed, V, E, text_mask, proprio, token_mask, layer_mask):
        if "tokens" not in routed.axes:
            return super().backbone(routed, V, E, text_mask, proprio, token_mask, layer_mask)
        z, keep, scores = self.fastv_z(routed, V, E, text_mask, proprio)
        k = keep.sum(-1)
        n_text = text_mask.sum(-1) if text_mask is not None else torch.full_like(k, E.shape[1])
        flops = fastv_backbone_flops(
            routed.config,
            n_text,
            k,
            routed.routing.fastv_layer,
            routed.teacher.backbone.block_flops,
        )
        return BackboneOut(z, flops, keep, scores)

    @staticmethod
    def fastv_z(
        routed: RoutedVLA,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``fastv_layer`` full layers, rank by the last token's attention in the next layer
        (:func:`fastv_keep`, inside the executor's score-row :class:`Prune`), then the rest on
        the kept vision tokens. Returns ``(z, keep mask, scores)``."""
        t = routed.teacher
        prune = Prune(routed.routing.fastv_layer + 1, keep=routed.routing.keep, n_vision=V.shape[1])
        tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
        run = run_backbone(t.backbone, tokens, positions, kpm, prune=prune)
        return run.z, run.token_mask, run.scores


class SimilarityCacheGates(GateSource):
    """The visual-similarity cache (no router): every step requests reuse, keyed on the pooled
    vision features alone."""

    def key_norm(self, delta_norm):
        return torch.zeros(delta_norm.shape[0], 1, device=delta_norm.device)

    def gates(self, routed, V, E, text_mask, *, prev_action, step_count, delta_norm, lookup, cache):
        if "cache" not in routed.axes:
            return Gates()
        return Gates(p_cache=torch.ones(V.shape[0], 1, device=V.device))


class StaticDropGates(GateSource):
    """Static layer drop (no router): the same layers skipped at every step."""

    def layer_mask(self, routed, probs, n):
        # a copy: the step's outputs are written in place downstream, and a view would carry
        # such a write into the buffer itself. The writer: TorchRL's ``Collector.reset()`` calls
        # ``self._carrier.zero_()`` (torchrl 0.15, collectors/_single.py), zeroing every tensor the
        # carrier still holds from the last step, this mask included
        return routed.static_layer_mask.expand(n, routed.config.n_layers).clone()


class ChunkStrideGates(GateSource):
    """Chunk-stride (no router, no gates): :meth:`~ac2vla_rl.models.routed.RoutedVLA.step`
    hands its steps to :func:`~ac2vla_rl.models.chunk_stride.chunk_stride_step`, which plans
    with the dense teacher every ``stride`` steps and runs nothing in between."""


_SOURCES: dict[str, type[GateSource]] = {
    "ac2": RouterGates,
    "visual-only": RouterGates,
    "fastv-style": FastVGates,
    "visual-similarity-cache": SimilarityCacheGates,
    "static-layer-drop": StaticDropGates,
    "chunk-stride": ChunkStrideGates,
}


def gate_source(method: str) -> GateSource:
    """The :class:`GateSource` of a method of :data:`~ac2vla_rl.models.routing.METHODS`."""
    if method not in _SOURCES:
        raise ValueError(f"unknown method {method!r}; accepted: {', '.join(sorted(_SOURCES))}")
    return _SOURCES[method]()
