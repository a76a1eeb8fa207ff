"""The routed VLA: Algorithm 1 of the paper over a frozen dense teacher, and its baselines.

:class:`RoutedVLA` holds the frozen :class:`~ac2vla_rl.models.DenseVLA` and a router, and
:meth:`RoutedVLA.step` runs one control step for a batch of envs:

1. ``V = f_vis(x)``, ``v_bar = MeanPool(V)``, the instruction tokens ``E`` (lines 1-3);
2. the cache key ``k = (Quant(||Delta a||), Hash(v_bar))`` and the availability probe, then the
   router's gates (lines 4-5; the probe is part of the cache cue ``s^c``);
3. a reuse request ``p_cache >= tau_cache``; a lookup only for requests; a hit reuses the cached
   ``z`` (lines 6-11);
4. for the samples without a hit only (a sub-batch: hit samples never enter the backbone):
   ``TopKMask``, ``BinGate``, ``Compact``, ``RoPEAlign`` and the compacted, layer-gated backbone
   (lines 12-16);
5. the DiT head on every sample's ``z`` (line 21). On a hit, ``RoutingConfig.hit_chunk`` says
   which chunk runs: the head's on the cached ``z`` (``"decode"``, the paper), that chunk
   advanced by the steps since the cached ``z`` was computed (``"shift"``), or the chunk decoded
   with the cached ``z``, stored beside it and advanced, with no head run (``"stored"``);
6. write-back of ``z`` and its chunk where requested and missed (lines 17-18).

The options (method, axes, budgets) are one :class:`~ac2vla_rl.models.routing.RoutingConfig`.
Each method (``"ac2"``, ``"visual-only"``, ``"fastv-style"``, ``"visual-similarity-cache"``,
``"static-layer-drop"``) supplies its gates through a
:class:`~ac2vla_rl.models.methods.GateSource`, so the step below is Algorithm 1 alone. An axis a
method has no decision for stays off. FLOPs are counted per sample with the formulas of
:mod:`ac2vla_rl.models.flops`.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> from ac2vla_rl.models.cache import CacheState
    >>> from ac2vla_rl.models.routed import RoutedVLA
    >>> from ac2vla_rl.models.routing import RoutingConfig
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2,
    ...                 image_size=84)
    >>> routed = RoutedVLA(DenseVLA(cfg), routing=RoutingConfig(keep_ratio=0.4,
    ...                                                          num_layers_skipped=1))
    >>> out = routed.step(torch.zeros(2, 3, 84, 84, dtype=torch.uint8), torch.zeros(2, 9),
    ...                   torch.tensor([[0], [1]]), prev_action=torch.zeros(2, 7),
    ...                   delta_norm=torch.zeros(2, 1), step_count=torch.zeros(2, 1),
    ...                   cache=CacheState.empty(2, slots=4, dim=32))
    >>> out.chunk.shape, out.token_mask.sum(-1).tolist(), out.layer_mask.sum(-1).tolist()
    (torch.Size([2, 16, 7]), [40, 40], [2, 2])
    >>> out.request.all().item(), out.hit.any().item(), out.cache.valid.sum(-1).tolist()
    (True, False, [1, 1])
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import nn

from ac2vla_rl.models.action_head import shift_chunk
from ac2vla_rl.models.cache import (
    CacheLookup,
    CacheState,
    cache_key,
    cache_lookup,
    cache_update,
    entry_lag,
    fresh_entries,
    hash_projection,
    latest_lookup,
    quantize_delta_norm,
    scene_change,
    vision_code,
    vision_pool,
    vision_pool_stats,
)
from ac2vla_rl.models.chunk_stride import chunk_stride_step
from ac2vla_rl.models.compaction import (
    _cell_sizes,
    cell_key_bias,
    compact_topk,
    keep_count,
    soft_token_scale,
)
from ac2vla_rl.models.executor import Prune, run_backbone
from ac2vla_rl.models.flops import (
    hash_flops,
    head_flops,
    other_flops,
    proprio_token_flops,
    vision_flops,
)
from ac2vla_rl.models.methods import Gates, gate_source
from ac2vla_rl.models.router import (
    ActionPriorRouter,
    RouterConfig,
    RouterOutput,
    token_budget_gate,
)
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.models.stage_timer import StageTimer
from ac2vla_rl.models.vla import DenseVLA

__all__ = ["CacheLookup", "RoutedStep", "RoutedVLA"]

#: how many distinct sets of executed layers a compiled routed step fuses into one graph each
#: (per sub-batch bucket and sequence); steps with other sets call the shared per-block graphs
FUSED_LAYER_SETS = 4


class RoutedStep(NamedTuple):
    """What :meth:`RoutedVLA.step` returns (batch ``B``).

    ``chunk`` ``[B, H+1, A]``; ``z`` ``[B, d]``; ``p_cache`` ``[B, 1]``; ``token_scores``
    ``[B, N_v]``; ``layer_probs`` ``[B, L]``; ``request``/``hit`` bool ``[B, 1]``;
    ``token_mask`` bool ``[B, N_v]`` and ``layer_mask`` bool ``[B, L]`` (what ran: all False on a
    hit); ``flops`` ``[B, 1]`` the step's counted FLOPs; ``cache`` the new :class:`CacheState` (None
    when the cache axis is off); ``cue`` ``[B, C]`` the router's cache cue (None without a
    router; distillation stores it as the router's input); ``available`` bool ``[B, 1]`` (the
    step's key was in the cache, requested or not) and ``cached_z`` ``[B, d]`` (that entry's
    feature, zeros elsewhere), None when the cache axis is off (distillation labels reuse with
    them). ``p_full`` ``[B, 1]``: the token budget gate's probability (None without that head).
    ``cached_chunk`` ``[B, H+1, A]``: with ``reuse="latest"``, the chunk a reuse executes from
    this step (the last plan's, advanced by its age; None otherwise).
    """

    chunk: torch.Tensor
    z: torch.Tensor
    p_cache: torch.Tensor
    token_scores: torch.Tensor
    layer_probs: torch.Tensor
    request: torch.Tensor
    hit: torch.Tensor
    token_mask: torch.Tensor
    layer_mask: torch.Tensor
    flops: torch.Tensor
    cache: CacheState | None
    cue: torch.Tensor | None = None
    available: torch.Tensor | None = None
    cached_z: torch.Tensor | None = None
    p_full: torch.Tensor | None = None
    cached_chunk: torch.Tensor | None = None

    @classmethod
    def dense(
        cls, chunk: torch.Tensor, z: torch.Tensor, flops: torch.Tensor, n_vision: int, n_layers: int
    ) -> RoutedStep:
        """A dense step's record: everything kept, nothing requested (``flops`` ``[B, 1]``)."""
        b, dev = chunk.shape[0], chunk.device
        ones, zeros = torch.ones, torch.zeros
        return cls(
            chunk=chunk,
            z=z,
            p_cache=zeros(b, 1, device=dev),
            token_scores=ones(b, n_vision, device=dev),
            layer_probs=ones(b, n_layers, device=dev),
            request=zeros(b, 1, dtype=torch.bool, device=dev),
            hit=zeros(b, 1, dtype=torch.bool, device=dev),
            token_mask=ones(b, n_vision, dtype=torch.bool, device=dev),
            layer_mask=ones(b, n_layers, dtype=torch.bool, device=dev),
            flops=flops,
            cache=None,
        )


class StepFront(NamedTuple):
    """Lines 1-9 of a step (:meth:`RoutedVLA.front`): the vision tokens ``V`` ``[B, N_v, d]``,
    the instruction tokens ``E`` and their mask, the cache lookup (None without the cache
    axis), the gates (None when no axis is on), and the compiled stages that ran them (None:
    eager)."""

    V: torch.Tensor
    E: torch.Tensor
    text_mask: torch.Tensor | None
    look: CacheLookup | None
    gates: Gates | None
    fast: Any


class MissRun(NamedTuple):
    """Lines 12-16 of a step for the whole batch (:meth:`RoutedVLA.run_misses`): ``z``
    ``[B, d]``, the counted FLOPs ``[B]`` (float64), what ran (``token_mask`` ``[B, N_v]``,
    ``layer_mask`` ``[B, L]``), the token scores (a method that chooses its tokens inside the
    backbone reports its own) and whether the fused compiled graph ran them."""

    z: torch.Tensor
    flops: torch.Tensor
    token_mask: torch.Tensor
    layer_mask: torch.Tensor
    token_scores: torch.Tensor | None
    fused: bool


class RoutedVLA(nn.Module):
    """A frozen dense teacher plus a router: Algorithm 1 per control step (module docstring).

    Args:
        teacher: the dense :class:`DenseVLA` (frozen here: ``requires_grad_(False)``).
        router: the router for ``"ac2"`` / ``"visual-only"`` (a new untrained one of
            ``router_config`` when None); not used (and not kept) by the other methods.
        routing: the routing options (:class:`~ac2vla_rl.models.routing.RoutingConfig`; its
            defaults when None).

    Keyword Args:
        router_config: the :class:`~ac2vla_rl.models.router.RouterConfig` of a new router.
        **overrides: :class:`RoutingConfig` fields that replace ``routing``'s (``keep_ratio=``,
            ``method=``, ...).

    Raises:
        ValueError: options that do not fit this teacher (``num_layers_skipped``,
            ``fastv_layer`` or ``static_drop`` beyond its depth, a keep count beyond its vision
            tokens), or a router with action-context inputs for ``"visual-only"``.
    """

    def __init__(
        self,
        teacher: DenseVLA,
        router: ActionPriorRouter | None = None,
        routing: RoutingConfig | None = None,
        *,
        router_config: RouterConfig | None = None,
        **overrides: Any,
    ):
        super().__init__()
        routing = (routing or RoutingConfig()).replace(**overrides)
        cfg = teacher.config
        self.teacher = teacher.requires_grad_(False).eval()
        self.routing = routing
        self.source = gate_source(routing.method)
        self.axes = routing.axes
        self._check(routing, cfg)
        if self.source.uses_router:
            if router is None:
                rc = router_config or RouterConfig()
                if routing.method == "visual-only":
                    rc = RouterConfig.from_dict({**rc.to_dict(), "action_context": False})
                router = ActionPriorRouter(cfg, rc)
            if routing.method == "visual-only" and router.config.action_context:
                raise ValueError("method 'visual-only' needs a router with action_context=False")
            if routing.tau_full < 1.0 and not router.config.budget_gate:
                raise ValueError(
                    f"tau_full {routing.tau_full} needs a router with a token budget gate "
                    "(RouterConfig(budget_gate=True)); this router has none: use tau_full 1.0"
                )
        else:
            router = None
        self.router = router
        rc = router.config if router is not None else (router_config or RouterConfig())
        self.router_config = rc
        bits = (
            routing.similarity_bits if routing.method == "visual-similarity-cache" else rc.hash_bits
        )
        self.register_buffer("hash_proj", hash_projection(cfg.d_model, bits, rc.hash_seed))
        # the hash's normalisation; set from typical scenes by calibrate_hash (until then: the
        # mean of the position embeddings and the patch bias, the constant part of v_bar)
        with torch.no_grad():
            center = teacher.vision_center()
        self.register_buffer("hash_center", center.detach().clone())
        self.register_buffer("hash_scale", torch.ones(cfg.d_model))
        self.hash_calibrated = False
        L = cfg.n_layers
        static_drop = routing.static_drop
        if static_drop is None:
            n = routing.num_layers_skipped if routing.num_layers_skipped is not None else L // 3
            static_drop = list(range(L - 1 - n, L - 1))
        mask = torch.ones(L, dtype=torch.bool)
        mask[static_drop] = False
        self.register_buffer("static_layer_mask", mask, persistent=False)
        self._fixed_flops_cache: dict[int | None, float] = {}
        #: a :class:`~ac2vla_rl.models.stage_timer.StageTimer` to time the stages of
        #: :meth:`step` (None: not timed)
        self.timer: StageTimer | None = None

    @staticmethod
    def _check(routing: RoutingConfig, cfg) -> None:
        """The options that depend on the teacher."""
        L = cfg.n_layers
        keep_count(cfg.n_vision, routing.keep)  # validates
        n = routing.num_layers_skipped
        if n is not None and not 0 <= n < L:
            raise ValueError(f"num_layers_skipped must be in [0, {L - 1}], got {n}")
        if not 0 <= routing.prune_after < L:
            raise ValueError(f"prune_after must be in [0, {L - 1}], got {routing.prune_after}")
        if routing.method == "chunk-stride" and routing.stride > cfg.chunk_len:
            raise ValueError(
                f"stride must be in [1, {cfg.chunk_len}] (the teacher's chunk holds "
                f"{cfg.chunk_len} actions), got {routing.stride}"
            )
        if routing.method == "fastv-style" and not 0 <= routing.fastv_layer < L:
            raise ValueError(f"fastv_layer must be in [0, {L - 1}], got {routing.fastv_layer}")
        for layer in routing.static_drop or ():
            if not 0 <= layer < L:
                raise ValueError(f"static_drop layer {layer} out of range [0, {L - 1}]")
        if routing.hit_chunk != "decode" and routing.cache_max_age is None:
            raise ValueError(
                f"hit_chunk {routing.hit_chunk!r} needs a cache_max_age: without one a hit "
                "refreshes its entry's age, so the steps since its z was computed are not known"
            )
        if routing.reuse == "latest" and routing.cache_max_age >= cfg.chunk_len:
            raise ValueError(
                f"reuse='latest' executes the last plan's chunk, whose {cfg.chunk_len} actions "
                f"last {cfg.chunk_len - 1} steps after the plan: cache_max_age must be in "
                f"[1, {cfg.chunk_len - 1}], got {routing.cache_max_age}"
            )
        if routing.tau_full < 1.0 and routing.prune_after > 0:
            raise ValueError(
                f"tau_full {routing.tau_full} (the token budget gate) needs prune_after 0, got "
                f"{routing.prune_after}: late pruning keeps the same count in every sample"
            )

    @property
    def config(self):
        """The teacher's :class:`VLAConfig`."""
        return self.teacher.config

    @property
    def method(self) -> str:
        """The routing method's name."""
        return self.routing.method

    @property
    def cache_slots(self) -> int:
        """Cache slots ``K`` per env (chunk-stride keeps its one chunk in one slot)."""
        return 1 if self.method == "chunk-stride" else self.routing.cache_slots

    def rekey(self, *, hash_bits: int | None = None, delta_max_norm: float | None = None) -> None:
        """Change the cache key's resolution: the vision hash's sign bits and the top of the
        ``Quant(||Delta a||)`` bins (the router's config is updated, so a saved router keeps
        the new key; the router's weights do not depend on either). Coarser keys hit more
        often; ``cache_max_age`` and the reuse gate bound what a coarse key reuses."""
        if self.router is None:
            raise ValueError(f"method {self.method!r} has no router whose key could change")
        changes: dict[str, Any] = {}
        if hash_bits is not None:
            changes["hash_bits"] = int(hash_bits)
        if delta_max_norm is not None:
            if not delta_max_norm > 0:
                raise ValueError(f"delta_max_norm must be > 0, got {delta_max_norm}")
            changes["delta_max_norm"] = float(delta_max_norm)
        if not changes:
            return
        rc = RouterConfig.from_dict({**self.router.config.to_dict(), **changes})
        self.router.config = rc
        self.router_config = rc
        if self.routing.method != "visual-similarity-cache":
            proj = hash_projection(self.teacher.config.d_model, rc.hash_bits, rc.hash_seed)
            self.hash_proj = proj.to(self.hash_proj.device)

    @torch.no_grad()
    def calibrate_hash(
        self,
        pixels: torch.Tensor | None = None,
        *,
        mean: torch.Tensor | None = None,
        std: torch.Tensor | None = None,
    ) -> None:
        """Set the vision hash's centre and per-feature scale from typical scenes: the mean and
        standard deviation of ``v_bar`` over ``pixels`` (or given directly as ``mean``/``std``).
        Without it the static scene content dominates ``v_bar`` and different scenes share a
        hash."""
        if pixels is not None:
            mean, std = vision_pool_stats(
                self.teacher.encode_vision, pixels.to(self.hash_center.device)
            )
        if mean is None or std is None:
            raise ValueError("calibrate_hash needs pixels, or both mean and std")
        self.hash_center.copy_(torch.as_tensor(mean).reshape(-1))
        self.hash_scale.copy_(torch.as_tensor(std).reshape(-1).clamp_min(1e-6))
        self.hash_calibrated = True

    def _fixed_flops(self, ddim_steps: int | None) -> float:
        """FLOPs every sample's step counts whatever it hits or keeps (vision, text/proprio,
        head, the cache key's hash, the router), computed once per ``ddim_steps``."""
        if ddim_steps not in self._fixed_flops_cache:
            cfg = self.config
            total = vision_flops(cfg) + other_flops(cfg) + head_flops(cfg, 1, ddim_steps)
            if "cache" in self.axes:
                total += hash_flops(cfg, self.hash_proj.shape[1])
            if self.router is not None and self.axes:
                total += self.router.flops(
                    cache="cache" in self.axes,
                    tokens="tokens" in self.axes,
                    layers="layers" in self.axes,
                )
            self._fixed_flops_cache[ddim_steps] = float(total)
        return self._fixed_flops_cache[ddim_steps]

    # -- Algorithm 1's parts ------------------------------------------------------------
    def expected_flops_share(
        self,
        task_id: torch.Tensor,
        p_reuse: torch.Tensor | None,
        p_full: torch.Tensor | None,
        layer_probs: torch.Tensor | None,
        ddim_steps: int | None = None,
    ) -> torch.Tensor:
        """A step's FLOPs share of the dense step's, in expectation under the router's gates,
        float ``[B]``, differentiable in them (the FLOPs target of distillation).

        ``p_reuse`` ``[B, 1]`` is the probability that the step reuses (the reuse gate's where
        a reuse is possible, 0 elsewhere; None: the cache axis is off); a re-plan keeps every
        vision token with probability ``p_full`` ``[B, 1]`` (None: the ``keep_ratio`` top-k
        when the token axis is on) and runs each layer with its ``layer_probs`` ``[B, L]``
        (None: every layer). The costs are those :meth:`step` counts: the fixed part (vision,
        instruction, router, hash, head), the backbone per layer from the teacher's cost model,
        and on a reuse no proprio token and, with ``hit_chunk="stored"``, no head.
        """
        t, cfg, r = self.teacher, self.config, self.routing
        dev = task_id.device
        n_text = t.instruction_lengths(task_id).to(dev).double()
        others = n_text + 2  # the instruction, the proprio and the readout tokens
        full = t.backbone.block_flops(others + cfg.n_vision)
        per_layer = full
        if "tokens" in self.axes:
            kept = t.backbone.block_flops(others + keep_count(cfg.n_vision, r.keep))
            per_layer = (
                kept
                if p_full is None
                else p_full.reshape(-1) * full + (1 - p_full.reshape(-1)) * kept
            )
        layers = cfg.n_layers if layer_probs is None else layer_probs.sum(-1).double()
        fixed = self._fixed_flops(ddim_steps)
        plan = fixed + per_layer * layers
        head = head_flops(cfg, 1, ddim_steps)
        dense = (
            vision_flops(cfg)
            + other_flops(cfg)
            + head
            + t.backbone.block_flops(others + cfg.n_vision) * cfg.n_layers
        )
        if p_reuse is None or "cache" not in self.axes:
            return plan / dense
        hit = fixed - proprio_token_flops(cfg) - (head if r.hit_chunk == "stored" else 0.0)
        q = p_reuse.reshape(-1).double()
        return (q * hit + (1 - q) * plan) / dense

    def route(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        prev_action: torch.Tensor,
        step_count: torch.Tensor,
        cue: torch.Tensor,
    ) -> RouterOutput:
        """Lines 4-5: the router's gates, with the heads of the axes that are on."""
        axes = self.axes
        return self.router(
            V,
            E,
            text_mask,
            prev_action,
            step_count,
            cue,
            cache="cache" in axes,
            tokens="tokens" in axes,
            layers="layers" in axes,
        )

    def lookup(self, V: torch.Tensor, key_norm: torch.Tensor, cache: CacheState) -> CacheLookup:
        """Lines 7-9: ``v_bar = MeanPool(V)``, ``k = (Quant(||Delta a||), Hash(v_bar))`` and
        ``C.Get(k)`` in each env's cache."""
        rc = self.router_config
        valid = fresh_entries(cache.valid, cache.age, self.routing.cache_max_age)
        if self.routing.reuse == "latest":
            return self._latest_lookup(V, key_norm, cache, valid)
        key = cache_key(
            key_norm,
            vision_pool(V),
            self.hash_proj,
            num_bins=rc.delta_bins,
            max_norm=rc.delta_max_norm,
            center=self.hash_center,
            scale=self.hash_scale,
        )
        hit, z, slot = cache_lookup(cache.z, cache.key, valid, key)
        chunk = cache.chunk[torch.arange(slot.shape[0], device=slot.device), slot.clamp_min(0)]
        return CacheLookup(key, hit, z, slot, chunk, entry_lag(cache.age, slot))

    def _latest_lookup(
        self, V: torch.Tensor, key_norm: torch.Tensor, cache: CacheState, valid: torch.Tensor
    ) -> CacheLookup:
        """``reuse="latest"``: the last plan younger than ``cache_max_age``, whatever its key.
        The key stores the unhashed vision code (:func:`vision_code`), so the next lookup can
        say how far the scene moved since (:func:`scene_change`)."""
        rc = self.router_config
        q = quantize_delta_norm(key_norm.reshape(-1), rc.delta_bins, rc.delta_max_norm)
        code = vision_code(vision_pool(V), self.hash_proj, self.hash_center, self.hash_scale)
        key = torch.stack((q.to(torch.int64), code), dim=-1)
        hit, z, slot = latest_lookup(cache.z, valid, cache.age)
        rows = torch.arange(slot.shape[0], device=slot.device)
        chunk = cache.chunk[rows, slot.clamp_min(0)]
        change = scene_change(code, cache.key[rows, slot.clamp_min(0), 1], rc.hash_bits)
        return CacheLookup(key, hit, z, slot, chunk, entry_lag(cache.age, slot), change)

    def backbone_z(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_mask: torch.Tensor | None,
        layer_mask: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lines 12-16: ``Compact`` and ``RoPEAlign`` (``token_mask``), the layer-gated backbone
        (``layer_mask``); returns ``z`` and the tokens in the sequence per sample ``[B]``
        (``[B, 2]``, before and after, when ``routing.prune_after`` prunes mid-backbone)."""
        t = self.teacher
        cells = self.routing.token_weighting == "cells"
        if token_mask is not None and self.routing.prune_after > 0:
            tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
            prune = Prune(self.routing.prune_after, token_mask, cells=cells)
            run = run_backbone(
                t.backbone,
                tokens,
                positions,
                kpm,
                layers=layer_mask,
                prune=prune,
                blocks=t.inference_blocks(),
            )
            return run.z, run.n_tokens
        if token_mask is not None:
            return t.compacted_z(
                V,
                E,
                text_mask,
                proprio,
                token_mask,
                layer_mask,
                cells=cells,
                blocks=t.inference_blocks(),
                timer=self.timer,
            )
        tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
        return t.gated_z(
            tokens, positions, kpm, layer_mask, blocks=t.inference_blocks(), timer=self.timer
        )

    def soft_z(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_scores: torch.Tensor | None,
        layer_alpha: torch.Tensor | None,
    ) -> torch.Tensor:
        """The training-time relaxation: ``e' = p e`` (soft_token_scale) and soft ``alpha``
        gated residuals on the full-length sequence; differentiable in the gates."""
        t = self.teacher
        if token_scores is not None:
            V = soft_token_scale(V, token_scores)
        tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
        soft = layer_alpha is not None
        return run_backbone(t.backbone, tokens, positions, kpm, layers=layer_alpha, soft=soft).z

    # -- one control step ---------------------------------------------------------------
    @torch.no_grad()
    def step(
        self,
        pixels: torch.Tensor,
        proprio: torch.Tensor,
        task_id: torch.Tensor,
        *,
        prev_action: torch.Tensor,
        delta_norm: torch.Tensor,
        step_count: torch.Tensor,
        cache: CacheState | None = None,
        generator: torch.Generator | None = None,
        ddim_steps: int | None = None,
    ) -> RoutedStep:
        """Algorithm 1 for a batch of envs (see the module docstring); ``delta_norm`` ``[B, 1]``
        is ``||Delta a||`` (``action_delta_norm``); ``cache`` is required when the cache axis is
        on."""
        if self.timer is not None:
            self.timer.start()
        if "cache" in self.axes and cache is None:
            raise ValueError(
                "the cache axis is on but no cache state was given: add "
                "CognitionCacheTransform(slots, feature_dim) to the env"
            )
        if self.method == "chunk-stride" and "cache" in self.axes:  # nothing of the below runs
            return self._chunk_stride(pixels, proprio, task_id, cache, generator, ddim_steps)
        # lines 1-9: vision and instruction tokens, the cache key and lookup, the gates
        front = self.front(pixels, task_id, prev_action, step_count, delta_norm, cache)
        # lines 6-11: request when p_cache >= tau_cache; a hit reuses the cached z
        request, hit = self.decide(front)
        # lines 12-16 on the samples without a hit only (a sub-batch)
        miss = (~hit).nonzero().reshape(-1)
        ran = self.run_misses(front, proprio, miss, ddim_steps)
        if ran.fused:
            self._lap("gated blocks")
        # the hits' z from the cache: nothing of theirs ran
        ran = self.scatter_hits(ran, front.look, hit, miss)
        self._lap("scatter")
        # line 21: the DiT head on every sample's z (hit_chunk "stored": on the misses only)
        chunk = self._head(ran.z, front.look, hit, miss, ran.flops, generator, ddim_steps)
        self._lap("head")
        # lines 17-18: write z (and its chunk) where requested and missed (LRU)
        new_cache = self.write_back_step(cache, front.look, ran.z, request, hit, chunk)
        self._lap("write_back")
        out = self.step_record(front, ran, request, hit, chunk, new_cache)
        self._lap("output")
        return out

    def _lap(self, *stages: str) -> None:
        """End the named stages of the step on the timer (when one is set)."""
        if self.timer is not None:
            for stage in stages:
                self.timer.lap(stage)

    def front(
        self,
        pixels: torch.Tensor,
        task_id: torch.Tensor,
        prev_action: torch.Tensor,
        step_count: torch.Tensor,
        delta_norm: torch.Tensor,
        cache: CacheState | None,
    ) -> StepFront:
        """Lines 1-9: ``V = f_vis(x)``, the instruction tokens, the cache key and ``C.Get`` (the
        probe is in the cue), the method's gates; one compiled graph on the compiled path."""
        t, b = self.teacher, pixels.shape[0]
        fast = t.active_compiled()
        if fast is not None:
            t.check_task_ids(task_id)
            state = self._graph_state()
            args = (pixels, task_id, prev_action, step_count, delta_norm, cache)
            out = fast.call("front", _front, b, self, *args, state=state)
            self._lap("vision", "hash+lookup", "router")
            return StepFront(*out, fast)
        V = t.encode_vision(pixels)
        E, text_mask = t.embed_text(task_id)
        self._lap("vision")
        look = None
        if "cache" in self.axes:
            look = self.lookup(V, self.source.key_norm(delta_norm), cache)
        self._lap("hash+lookup")
        gates = self.gates(V, E, text_mask, prev_action, step_count, delta_norm, look, cache)
        self._lap("router")
        return StepFront(V, E, text_mask, look, gates, None)

    def decide(self, front: StepFront) -> tuple[torch.Tensor, torch.Tensor]:
        """Lines 6-11: the reuse request ``p_cache >= tau_cache`` (``tau_cache = 1.0`` disables
        reuse) and the hits (requested and found), bool ``[B]`` each."""
        b, dev = front.V.shape[0], front.V.device
        request = torch.zeros(b, dtype=torch.bool, device=dev)
        hit = torch.zeros(b, dtype=torch.bool, device=dev)
        if front.look is not None and self.routing.tau_cache < 1.0:
            request = front.gates.p_cache.reshape(-1) >= self.routing.tau_cache
            hit = front.look.hit & request
        return request, hit

    def _budget(self, front: StepFront, miss: torch.Tensor) -> torch.Tensor | None:
        """The token budget gate: bool ``[M]``, the missed samples that keep every vision token
        (None when the gate is off: ``tau_full`` 1.0, and no host synchronisation)."""
        g = front.gates
        on = g is not None and g.p_full is not None and self.routing.tau_full < 1.0
        if on and "tokens" in self.axes:
            return token_budget_gate(g.p_full[miss], self.routing.tau_full)
        return None

    def run_misses(
        self, front: StepFront, proprio: torch.Tensor, miss: torch.Tensor, ddim_steps: int | None
    ) -> MissRun:
        """Lines 12-16 for the samples ``miss`` ``[M]`` that run the backbone: ``TopKMask``,
        ``BinGate``, ``Compact``, ``RoPEAlign`` and the compacted layer-gated backbone, fused into
        one compiled graph where it can be (:meth:`_fused_misses`), per block otherwise
        (:meth:`_eager_misses`). Returns the batch's ``z``, FLOPs and masks with the misses'
        written (the hits' rows still zero / all kept)."""
        cfg, V = self.config, front.V
        b, dev = V.shape[0], V.device
        scores = None if front.gates is None else front.gates.token_scores
        base = MissRun(
            z=torch.zeros(b, cfg.d_model, device=dev, dtype=V.dtype),
            flops=torch.full((b,), self._fixed_flops(ddim_steps), device=dev, dtype=torch.float64),
            token_mask=torch.ones(b, cfg.n_vision, dtype=torch.bool, device=dev),
            layer_mask=torch.ones(b, cfg.n_layers, dtype=torch.bool, device=dev),
            token_scores=scores,
            fused=False,
        )
        if not miss.numel():
            return base
        full = self._budget(front, miss)
        keep = self.routing.keep
        fused = front.fast is not None and self._fusable(scores)
        if fused and full is not None:
            n_full = int(full.sum())
            if n_full == miss.numel():
                keep = 1.0
            elif n_full:
                fused = False  # different counts per sample: the per-block path pads them
        if fused:
            out = self._fused_misses(front, proprio, miss, keep, base)
            if out is not None:
                return out
        return self._eager_misses(front, proprio, miss, full, base)

    def _write_rows(self, base: MissRun, miss: torch.Tensor, **rows: Any) -> MissRun:
        """``base`` with the misses' rows replaced (the whole tensors when every sample
        missed: no masked writes); a None row leaves the base as it is."""
        b = base.z.shape[0]
        out = base._asdict()
        for name, value in rows.items():
            if value is None:
                continue
            if name == "flops":
                value = base.flops + value.to(base.flops.dtype) if miss.numel() == b else value
            if miss.numel() == b:
                out[name] = value.to(base.z.dtype) if name == "z" else value
            elif name == "flops":
                out[name] = base.flops.clone()
                out[name][miss] += value.to(base.flops.dtype)
            else:
                out[name] = out[name].clone() if name == "token_scores" else out[name]
                out[name][miss] = value.to(out[name].dtype) if name == "z" else value
        return MissRun(**out)

    def _fused_misses(
        self, front: StepFront, proprio: torch.Tensor, miss: torch.Tensor, keep, base: MissRun
    ) -> MissRun | None:
        """Lines 12-16 as one compiled graph (:meth:`_fused_backbone`); None when this step's
        layer set is not fused (the per-block path runs it then)."""
        m, b = miss.numel(), front.V.shape[0]
        lmask = None
        if "layers" in self.axes:
            probs = front.gates.layer_probs
            lmask = self.source.layer_mask(self, None if probs is None else probs[miss], m)
        self._lap("masks", "compaction")  # TopKMask and Compact run inside the fused graph
        sub = (lambda x: x) if m == b else (lambda x: x[miss])  # no copy when all miss
        text_mask = None if front.text_mask is None else sub(front.text_mask)
        scores = sub(front.gates.token_scores)
        args = (sub(front.V), sub(front.E), text_mask, sub(proprio), scores, lmask, keep)
        out = self._fused_backbone(front.fast, *args)
        if out is None:
            return None
        z_m, tmask, flops_m = out
        run = self._write_rows(base, miss, z=z_m, flops=flops_m, token_mask=tmask)
        return self._write_rows(run, miss, layer_mask=lmask)._replace(fused=True)

    def _eager_misses(
        self,
        front: StepFront,
        proprio: torch.Tensor,
        miss: torch.Tensor,
        full: torch.Tensor | None,
        base: MissRun,
    ) -> MissRun:
        """Lines 12-16 per block: the method's masks for the misses, then its backbone (the
        compacted layer-gated one, or FastV's, which chooses the tokens inside it)."""
        g, source, b = front.gates, self.source, front.V.shape[0]
        tmask = lmask = None
        if "tokens" in self.axes:
            scores = None if base.token_scores is None else base.token_scores[miss]
            tmask = source.token_mask(self, scores)
            if full is not None and tmask is not None:
                tmask = tmask | full[:, None]
        if "layers" in self.axes:
            probs = g.layer_probs
            lmask = source.layer_mask(self, None if probs is None else probs[miss], miss.numel())
        mm = None if front.text_mask is None else front.text_mask[miss]
        self._lap("masks")
        out = source.backbone(self, front.V[miss], front.E[miss], mm, proprio[miss], tmask, lmask)
        scores = base.token_scores
        if out.token_mask is not None:
            tmask = out.token_mask
            scores = torch.ones(b, self.config.n_vision, device=front.V.device)
            scores = scores.to(out.token_scores.dtype)
        run = self._write_rows(base._replace(token_scores=scores), miss, z=out.z, flops=out.flops)
        rows = {"token_mask": tmask, "layer_mask": lmask}
        if out.token_mask is not None:
            rows["token_scores"] = out.token_scores
        return self._write_rows(run, miss, **rows)

    def scatter_hits(
        self, ran: MissRun, look: CacheLookup | None, hit: torch.Tensor, miss: torch.Tensor
    ) -> MissRun:
        """The hits' rows: the cached ``z``, nothing kept or run, and no proprio token built."""
        b, cfg = hit.shape[0], self.config
        if not miss.numel():  # every sample hit: no masked writes
            return ran._replace(
                z=look.z.to(ran.z.dtype),
                flops=ran.flops - proprio_token_flops(cfg),
                token_mask=torch.zeros_like(ran.token_mask),
                layer_mask=torch.zeros_like(ran.layer_mask),
            )
        if miss.numel() < b:
            ran.z[hit] = look.z[hit].to(ran.z.dtype)
            ran.flops[hit] -= proprio_token_flops(cfg)
            ran.token_mask[hit] = False
            ran.layer_mask[hit] = False
        return ran

    def write_back_step(
        self,
        cache: CacheState | None,
        look: CacheLookup | None,
        z: torch.Tensor,
        request: torch.Tensor,
        hit: torch.Tensor,
        chunk: torch.Tensor,
    ) -> CacheState | None:
        """Lines 17-18 (:meth:`write_back`; one compiled graph on the compiled path), None when
        the cache axis is off."""
        if look is None:
            return None
        fast = self.teacher.active_compiled()
        if fast is None:
            return self.write_back(cache, look, z, request, hit, chunk)
        args = (cache, look, z, request, hit, chunk)
        return fast.call(
            "write_back", _write_back, z.shape[0], self, *args, state=self._graph_state()
        )

    def step_record(
        self,
        front: StepFront,
        ran: MissRun,
        request: torch.Tensor,
        hit: torch.Tensor,
        chunk: torch.Tensor,
        cache: CacheState | None,
    ) -> RoutedStep:
        """The step's :class:`RoutedStep` (the gates a method does not have as their neutral
        values: ``p_cache`` 0, every token and layer scored 1)."""
        g, look, cfg = front.gates, front.look, self.config
        b, dev = chunk.shape[0], chunk.device
        p_cache = None if g is None else g.p_cache
        layer_probs = None if g is None else g.layer_probs
        scores = ran.token_scores
        return RoutedStep(
            chunk=chunk,
            z=ran.z,
            p_cache=p_cache if p_cache is not None else torch.zeros(b, 1, device=dev),
            token_scores=scores if scores is not None else torch.ones(b, cfg.n_vision, device=dev),
            layer_probs=layer_probs
            if layer_probs is not None
            else torch.ones(b, cfg.n_layers, device=dev),
            request=request[:, None],
            hit=hit[:, None],
            token_mask=ran.token_mask,
            layer_mask=ran.layer_mask,
            flops=ran.flops[:, None].float(),
            cache=cache,
            cue=None if g is None else g.cue,
            available=None if look is None else look.hit[:, None],
            cached_z=None if look is None else look.z,
            p_full=None if g is None else g.p_full,
            cached_chunk=None
            if look is None or look.change is None
            else shift_chunk(look.chunk, look.lag),
        )

    def _chunk_stride(
        self,
        pixels: torch.Tensor,
        proprio: torch.Tensor,
        task_id: torch.Tensor,
        cache: CacheState,
        generator: torch.Generator | None,
        ddim_steps: int | None,
    ) -> RoutedStep:
        """The ``"chunk-stride"`` method's step (:mod:`ac2vla_rl.models.chunk_stride`): a step
        that plans keeps every token and layer; one that executes its stored chunk reports a
        cache request and hit, no tokens, no layers and 0 FLOPs."""
        cfg = self.config
        out = chunk_stride_step(
            self.teacher,
            self.routing.stride,
            pixels,
            proprio,
            task_id,
            cache,
            generator=generator,
            ddim_steps=ddim_steps,
        )
        b = pixels.shape[0]
        ran, reuse = out.plan[:, None], ~out.plan[:, None]
        tokens, layers = ran.expand(b, cfg.n_vision).clone(), ran.expand(b, cfg.n_layers).clone()
        return RoutedStep(
            chunk=out.chunk,
            z=out.z,
            p_cache=reuse.float(),
            token_scores=tokens.float(),
            layer_probs=layers.float(),
            request=reuse,
            hit=reuse,
            token_mask=tokens,
            layer_mask=layers,
            flops=out.flops[:, None].float(),
            cache=out.cache,
        )

    def _graph_state(self) -> tuple:
        """What the compiled routed stages read from the model besides tensors (the ``state``
        of :meth:`CompiledVLA.call <ac2vla_rl.models.compiled.CompiledVLA.call>`): the routing
        and router options, the axes, the mode and the hash calibration flag."""

        def values(options) -> tuple:
            return tuple(tuple(v) if isinstance(v, list) else v for v in vars(options).values())

        return (
            values(self.routing),
            values(self.router_config),
            self.axes,
            self.training,
            self.hash_calibrated,
            type(self.router),
            type(self.source),
        )

    def _fusable(self, token_scores: torch.Tensor | None) -> bool:
        """Whether a compiled step may run lines 12-16 as one graph: the router's ``TopKMask``
        tokens (no late pruning) and its ``BinGate`` layers."""
        return (
            token_scores is not None
            and getattr(self.source, "fusable", False)
            and self.routing.prune_after == 0
        )

    def _fused_backbone(
        self,
        fast,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_scores: torch.Tensor,
        layer_mask: torch.Tensor | None,
        keep: float | int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """Lines 12-16 for the samples that run the backbone, through one compiled graph per
        sub-batch bucket, kept count (``keep``: the routing's ``keep`` when None),
        instruction length and set of executed layers (:func:`_fused_z`). Returns ``z``, the
        keep mask and the backbone FLOPs, or None when the samples execute different layer
        sets, or a set beyond the first
        :data:`FUSED_LAYER_SETS` this model fused (then the per-block path runs them)."""
        L = self.config.n_layers
        if layer_mask is None:
            layers = tuple(range(L))
        else:
            if layer_mask.shape[0] > 1 and not bool((layer_mask == layer_mask[:1]).all()):
                return None
            layers = tuple(layer_mask[0].nonzero().reshape(-1).tolist())
        seen = self.__dict__.setdefault("_fused_layer_sets", set())
        if layers not in seen:
            if len(seen) >= FUSED_LAYER_SETS:  # bound the graphs: other sets run per block
                return None
            seen.add(layers)
        # the positions after the patches: text slot n at 1 + N_v + n, then proprio and
        # cognition; the text slots no sample uses are dropped with their positions, as
        # assemble does
        n_v, n_text = V.shape[1], E.shape[1]
        tails = self.__dict__.setdefault("_tail_positions", {})  # built once per shape
        tail = tails.get((n_v, n_text, V.device))
        if tail is None:
            tail = tails[(n_v, n_text, V.device)] = (
                torch.arange(n_text + 2, device=V.device) + 1 + n_v
            )
        if text_mask is not None:
            used = text_mask.any(0)
            if not bool(used.all()):
                E, text_mask = E[:, used], text_mask[:, used]
                tail = torch.cat((tail[:n_text][used], tail[n_text:]))
            if bool(text_mask.all()):
                text_mask = None
        tail = tail.expand(V.shape[0], -1)
        keep = self.routing.keep if keep is None else keep
        z, mask, n_tok = fast.call(
            ("fused", layers, keep),
            _fused_z,
            V.shape[0],
            self,
            V,
            E,
            text_mask,
            proprio,
            token_scores,
            tail,
            layers,
            keep,
            state=self._graph_state(),
        )
        return z, mask, self.teacher.backbone_flops(n_tok, len(layers))

    def gates(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        prev_action: torch.Tensor,
        step_count: torch.Tensor,
        delta_norm: torch.Tensor,
        look: CacheLookup | None,
        cache: CacheState | None,
    ) -> Gates | None:
        """Lines 4-5: the method's gates (None when no axis is on)."""
        if not self.axes:
            return None
        return self.source.gates(
            self,
            V,
            E,
            text_mask,
            prev_action=prev_action,
            step_count=step_count,
            delta_norm=delta_norm,
            lookup=look,
            cache=cache,
        )

    def _head(
        self,
        z: torch.Tensor,
        look: CacheLookup | None,
        hit: torch.Tensor,
        miss: torch.Tensor,
        flops: torch.Tensor,
        generator: torch.Generator | None,
        ddim_steps: int | None,
    ) -> torch.Tensor:
        """Line 21, the action chunks ``[B, H+1, A]``: the DiT head on ``z``, and on a cache hit
        the chunk ``routing.hit_chunk`` asks for (``flops`` ``[B]`` loses the head's FLOPs on
        the hits that do not run it)."""
        t, mode = self.teacher, self.routing.hit_chunk
        b = z.shape[0]
        if look is None or mode == "decode" or miss.numel() == b:
            return t.sample_actions(z, generator=generator, steps=ddim_steps)
        # a reused z saw an older frame: its chunk is advanced to this step (a key found but
        # not requested is a miss: no shift)
        lag = torch.where(hit, look.lag, torch.zeros_like(look.lag))
        if mode == "shift":
            chunk = t.sample_actions(z, generator=generator, steps=ddim_steps)
            return shift_chunk(chunk, lag)
        # "stored": the chunk decoded with the cached z, advanced; the head runs on misses only
        chunk = shift_chunk(look.chunk, lag).to(z.dtype)
        flops -= hit.to(flops.dtype) * head_flops(self.config, 1, ddim_steps)  # no host sync
        if miss.numel():
            chunk[miss] = t.sample_actions(z[miss], generator=generator, steps=ddim_steps).to(
                chunk.dtype
            )
        return chunk

    def write_back(
        self,
        cache: CacheState,
        look: CacheLookup,
        z: torch.Tensor,
        request: torch.Tensor,
        hit: torch.Tensor,
        chunk: torch.Tensor,
    ) -> CacheState:
        """Lines 17-18: ``C.Put(k, z)`` (and the chunk decoded from ``z``) where requested and
        missed, the hit slot refreshed (LRU, unless ``cache_max_age`` bounds reuse), and the
        episode's hit/request counts."""
        new_z, new_key, new_valid, new_age, new_chunk = cache_update(
            cache.z,
            cache.key,
            cache.valid,
            cache.age,
            look.key,
            z,
            hit_slot=torch.where(hit, look.slot, torch.full_like(look.slot, -1)),
            # "latest": every plan is stored (the next step may execute it); "key": requested ones
            write=~hit if self.routing.reuse == "latest" else request & ~hit,
            refresh_hits=self.routing.cache_max_age is None,
            chunk=cache.chunk,
            new_chunk=chunk,
        )
        return CacheState(
            new_z,
            new_key,
            new_valid,
            new_age,
            cache.hits + hit[:, None].long(),
            cache.requests + request[:, None].long(),
            new_chunk,
        )


def _front(
    routed: RoutedVLA,
    pixels: torch.Tensor,
    task_id: torch.Tensor,
    prev_action: torch.Tensor,
    step_count: torch.Tensor,
    delta_norm: torch.Tensor,
    cache: CacheState | None,
):
    """Lines 1-9 of a step as one function (what the compiled path runs as one graph): vision
    and instruction tokens, the cache key and lookup, the gates."""
    t = routed.teacher
    V = t.encode_vision(pixels, traced=True)
    E, text_mask = t.embed_text(task_id, checked=False)
    look = None
    if "cache" in routed.axes:
        look = routed.lookup(V, routed.source.key_norm(delta_norm), cache)
    gates = routed.gates(V, E, text_mask, prev_action, step_count, delta_norm, look, cache)
    return V, E, text_mask, look, gates


def _write_back(
    routed: RoutedVLA,
    cache: CacheState,
    look: CacheLookup,
    z: torch.Tensor,
    request: torch.Tensor,
    hit: torch.Tensor,
    chunk: torch.Tensor,
) -> CacheState:
    """:meth:`RoutedVLA.write_back` (lines 17-18) as a module-level function (what the compiled
    path runs as one graph)."""
    return routed.write_back(cache, look, z, request, hit, chunk)


def _fused_z(
    routed: RoutedVLA,
    V: torch.Tensor,
    E: torch.Tensor,
    text_mask: torch.Tensor | None,
    proprio: torch.Tensor,
    token_scores: torch.Tensor,
    tail_positions: torch.Tensor,
    layers: tuple[int, ...],
    keep: float | int | None = None,
):
    """Lines 12-16 of a step as one function, free of host synchronisation (what the compiled
    path runs as one graph): ``TopKMask`` on the token scores, ``Compact`` (the kept tokens in
    their original order), ``RoPEAlign``, the proportional-attention bias (``cells``), the
    executed ``layers`` only (a skipped layer is not computed) and the final norm. The same
    computation as :meth:`RoutedVLA.backbone_z` on :func:`topk_mask`'s mask; ``text_mask`` has
    no slot that every sample pads (``assemble``'s trimming, done by the caller), or is None;
    ``tail_positions`` ``[B, n_text + 2]`` are the RoPE positions of the text, proprio and
    cognition tokens (eq. rope_text, with the trimmed slots' positions removed); ``keep`` the
    kept share or count (None: the routing's ``keep``; 1.0 on the steps the token budget
    gate gives every token). Returns ``z``, the keep mask ``[B, N_v]`` and the tokens in the
    sequence ``[B]``."""
    t, cfg = routed.teacher, routed.config
    b, n_v, d = V.shape
    keep = routed.routing.keep if keep is None else keep
    kept, index, mask = compact_topk(V, token_scores, keep)
    k = index.shape[1]
    positions = torch.cat((index + 1, tail_positions), dim=1)  # eqs. rope_patch, rope_text
    tokens = torch.cat((kept, E, t.embed_proprio(proprio), t.readout_token(b)), dim=1)
    kpm = None
    if text_mask is not None:
        ones = text_mask.new_ones(b, k)
        kpm = torch.cat((ones, text_mask, text_mask.new_ones(b, 2)), dim=1)
    attn_mask = kpm
    if routed.routing.token_weighting == "cells":
        sizes = _cell_sizes(mask, cfg.grid).gather(1, index).to(tokens.dtype)
        bias = torch.cat((cell_key_bias(sizes), tokens.new_zeros(b, tokens.shape[1] - k)), dim=1)
        attn_mask = bias if kpm is None else bias.masked_fill(~kpm, float("-inf"))
    run = run_backbone(t.backbone, tokens, positions, kpm, layers=layers, attn_mask=attn_mask)
    return run.z, mask, run.n_tokens
