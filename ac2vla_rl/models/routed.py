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
   (lines 12-16); write-back of ``z`` where requested and missed (lines 17-18);
5. the DiT head on every sample's ``z`` (line 21).

Methods (``method=``), all in this framework and on the same frozen backbone:

- ``"ac2"``: the action-prior router (:class:`~ac2vla_rl.models.router.ActionPriorRouter`);
- ``"visual-only"``: the same router without its action-context inputs;
- ``"fastv-style"``: no router; after ``fastv_layer`` full layers, keep the vision tokens the
  cognition (last) token attends to most, for the remaining layers;
- ``"visual-similarity-cache"``: no router; always request, with a key from the pooled vision
  features alone (a coarser hash, no action cue): reuse when the scene barely changed;
- ``"static-layer-drop"``: no router; the same layers skipped at every step.

Axes (``axes=``) switch cache reuse, token pruning and layer skipping on or off; an axis a method
has no decision for stays off.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> from ac2vla_rl.models.routed import CacheState, RoutedVLA
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2)
    >>> routed = RoutedVLA(DenseVLA(cfg), keep_ratio=0.4, num_layers_skipped=1)
    >>> out = routed.step(torch.zeros(2, 3, 84, 84, dtype=torch.uint8), torch.zeros(2, 9),
    ...                   torch.tensor([[0], [1]]), prev_action=torch.zeros(2, 7),
    ...                   action_delta=torch.zeros(2, 7), step_count=torch.zeros(2, 1),
    ...                   cache=CacheState.empty(2, slots=4, dim=32))
    >>> out.chunk.shape, out.token_mask.sum(-1).tolist(), out.layer_mask.sum(-1).tolist()
    (torch.Size([2, 16, 7]), [40, 40], [2, 2])
    >>> out.request.all().item(), out.hit.any().item(), out.cache.valid.sum(-1).tolist()
    (True, False, [1, 1])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import nn

from ac2vla_rl.models.backbone import Block
from ac2vla_rl.models.cache import (
    cache_key,
    cache_lookup,
    cache_update,
    delta_proxy,
    hash_projection,
    vision_pool,
    vision_pool_stats,
)
from ac2vla_rl.models.compaction import compact, keep_count, rope_align, soft_token_scale, topk_mask
from ac2vla_rl.models.flops import backbone_layer_flops, head_flops, other_flops, vision_flops
from ac2vla_rl.models.layer_skip import bin_gate, run_gated_blocks
from ac2vla_rl.models.rope import RopeAngles
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig, cache_cue
from ac2vla_rl.models.vla import DenseVLA
from ac2vla_rl.transforms.action_context import quantize_delta_norm

__all__ = [
    "AXES",
    "METHODS",
    "CacheState",
    "RoutedStep",
    "RoutedVLA",
    "block_with_last_attention",
    "fastv_keep",
    "parse_axes",
]

#: the three ways of saving compute
AXES = ("cache", "tokens", "layers")
#: routing methods and the axes each can decide
METHODS: dict[str, tuple[str, ...]] = {
    "ac2": AXES,
    "visual-only": AXES,
    "fastv-style": ("tokens",),
    "visual-similarity-cache": ("cache",),
    "static-layer-drop": ("layers",),
}


def parse_axes(mode: str | Sequence[str]) -> frozenset[str]:
    """``"dense"`` (none), ``"routed"`` (all three), an axis name, ``"tokens+layers"``, or a list."""
    if isinstance(mode, str):
        if mode == "dense":
            return frozenset()
        if mode == "routed":
            return frozenset(AXES)
        parts = mode.split("+")
    else:
        parts = list(mode)
    bad = [p for p in parts if p not in AXES]
    if bad:
        raise ValueError(
            f"unknown mode {mode!r}: use 'dense', 'routed', one of {AXES} or a '+'-joined "
            f"combination such as 'tokens+layers'"
        )
    return frozenset(parts)


class CacheState(NamedTuple):
    """One batch of per-env caches: ``z`` ``[B, K, d]``, ``key`` ``[B, K, 2]``, ``valid``
    ``[B, K]``, ``age`` ``[B, K]``, ``hits`` ``[B, 1]``, ``requests`` ``[B, 1]`` (the
    :class:`~ac2vla_rl.transforms.CognitionCacheTransform` entries)."""

    z: torch.Tensor
    key: torch.Tensor
    valid: torch.Tensor
    age: torch.Tensor
    hits: torch.Tensor
    requests: torch.Tensor

    @classmethod
    def empty(cls, batch: int, slots: int, dim: int, device: Any = None) -> CacheState:
        """An empty cache for ``batch`` envs."""
        zl = torch.zeros
        return cls(
            zl(batch, slots, dim, device=device),
            zl(batch, slots, 2, dtype=torch.long, device=device),
            zl(batch, slots, dtype=torch.bool, device=device),
            zl(batch, slots, dtype=torch.long, device=device),
            zl(batch, 1, dtype=torch.long, device=device),
            zl(batch, 1, dtype=torch.long, device=device),
        )


class RoutedStep(NamedTuple):
    """What :meth:`RoutedVLA.step` returns (batch ``B``).

    ``chunk`` ``[B, H+1, A]``; ``z`` ``[B, d]``; ``p_cache`` ``[B, 1]``; ``token_scores``
    ``[B, N_v]``; ``layer_probs`` ``[B, L]``; ``request``/``hit`` bool ``[B, 1]``;
    ``token_mask`` bool ``[B, N_v]`` and ``layer_mask`` bool ``[B, L]`` (what ran: all False on a
    hit); ``flops`` ``[B, 1]`` the step's counted FLOPs; ``cache`` the new :class:`CacheState` (None
    when the cache axis is off).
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


def block_with_last_attention(
    block: Block, h: torch.Tensor, angles: RopeAngles, key_padding_mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One block's forward, also returning the last token's attention ``[B, S]`` (head mean).

    The same computation as ``block(h, angles, mask)``; the attention weights come from
    ``Attention(..., last_scores=True)``: one extra ``1 x S`` score row per head, not a second
    pass.
    """
    a, scores = block.attn(block.ln1(h), angles, key_padding_mask, last_scores=True)
    h = h + a
    return h + block.mlp(block.ln2(h)), scores


def fastv_keep(attention: torch.Tensor, n_vision: int, keep: float | int) -> torch.Tensor:
    """FastV-style ranking: keep mask ``[B, n_vision]`` of the vision tokens the last token
    attends to most (``attention`` ``[B, S]``, vision tokens first)."""
    return topk_mask(attention[:, :n_vision], keep)


class RoutedVLA(nn.Module):
    """A frozen dense teacher plus a router: Algorithm 1 per control step (module docstring).

    Args:
        teacher: the dense :class:`DenseVLA` (frozen here: ``requires_grad_(False)``).
        router: the router for ``"ac2"`` / ``"visual-only"`` (a new untrained one of
            ``router_config`` when None); unused by the other methods.

    Keyword Args:
        method: one of :data:`METHODS`.
        axes: ``"routed"`` (all), ``"dense"`` (none), an axis or ``"a+b"`` (:func:`parse_axes`).
        keep_ratio: vision tokens kept (ratio in ``(0, 1]`` or a count) when pruning.
        tau_cache: reuse request threshold (``p_cache >= tau_cache``; 1.0 disables reuse).
        layer_threshold: ``BinGate`` threshold.
        max_layers_skipped: cap on layers skipped per step (None: no cap).
        num_layers_skipped: force exactly this many skipped (the least probable; a budget for an
            untrained router, and the static method's count). Overrides the threshold.
        cache_slots: slots ``K`` per env.
        fastv_layer: full layers before FastV-style pruning.
        static_drop: layers the static method skips (default: the ``num_layers_skipped``
            (default ``L // 3``) layers just below the last one).
        similarity_bits: hash bits of the visual-similarity cache.
        router_config: for a new router.
    """

    def __init__(
        self,
        teacher: DenseVLA,
        router: ActionPriorRouter | None = None,
        *,
        method: str = "ac2",
        axes: str | Sequence[str] = "routed",
        keep_ratio: float | int = 0.4,
        tau_cache: float = 0.2,
        layer_threshold: float = 0.5,
        max_layers_skipped: int | None = None,
        num_layers_skipped: int | None = None,
        cache_slots: int = 4,
        fastv_layer: int = 2,
        static_drop: Sequence[int] | None = None,
        similarity_bits: int = 8,
        router_config: RouterConfig | None = None,
    ):
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
        cfg = teacher.config
        self.teacher = teacher.requires_grad_(False).eval()
        self.method = method
        self.axes = parse_axes(axes) & frozenset(METHODS[method])
        keep_count(cfg.n_vision, keep_ratio)  # validates
        self.keep_ratio = keep_ratio
        if not 0.0 <= tau_cache <= 1.0:
            raise ValueError(f"tau_cache must be in [0, 1], got {tau_cache}")
        self.tau_cache = float(tau_cache)
        self.layer_threshold = float(layer_threshold)
        self.max_layers_skipped = max_layers_skipped
        L = cfg.n_layers
        if num_layers_skipped is not None and not 0 <= num_layers_skipped < L:
            raise ValueError(
                f"num_layers_skipped must be in [0, {L - 1}], got {num_layers_skipped}"
            )
        self.num_layers_skipped = num_layers_skipped
        if cache_slots < 1:
            raise ValueError(f"cache_slots must be >= 1, got {cache_slots}")
        self.cache_slots = int(cache_slots)
        if method == "fastv-style" and not 0 <= fastv_layer < L:
            raise ValueError(f"fastv_layer must be in [0, {L - 1}], got {fastv_layer}")
        self.fastv_layer = int(fastv_layer)
        if method in ("ac2", "visual-only"):
            if router is None:
                rc = router_config or RouterConfig()
                if method == "visual-only":
                    rc = RouterConfig.from_dict({**rc.to_dict(), "action_context": False})
                router = ActionPriorRouter(cfg, rc)
            if method == "visual-only" and router.config.action_context:
                raise ValueError("method 'visual-only' needs a router with action_context=False")
        self.router = router
        rc = router.config if router is not None else (router_config or RouterConfig())
        self.router_config = rc
        bits = similarity_bits if method == "visual-similarity-cache" else rc.hash_bits
        self.register_buffer("hash_proj", hash_projection(cfg.d_model, bits, rc.hash_seed))
        # the hash's normalisation; set from typical scenes by calibrate_hash (until then: the
        # mean of the position embeddings and the patch bias, the constant part of v_bar)
        with torch.no_grad():
            center = teacher.vision.position_embeddings().mean(0) + teacher.vision.patch.bias
        self.register_buffer("hash_center", center.detach().clone())
        self.register_buffer("hash_scale", torch.ones(cfg.d_model))
        self.hash_calibrated = False
        if static_drop is None:
            n = num_layers_skipped if num_layers_skipped is not None else L // 3
            static_drop = list(range(L - 1 - n, L - 1))
        mask = torch.ones(L, dtype=torch.bool)
        for layer in static_drop:
            if not 0 <= layer < L:
                raise ValueError(f"static_drop layer {layer} out of range [0, {L - 1}]")
            mask[layer] = False
        self.register_buffer("static_layer_mask", mask, persistent=False)
        self._fixed_flops_cache: dict[int | None, float] = {}

    @property
    def config(self):
        """The teacher's :class:`VLAConfig`."""
        return self.teacher.config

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
                total += 2 * cfg.d_model * self.hash_proj.shape[1]
            if self.router is not None and self.axes:
                total += self.router.flops(
                    cache="cache" in self.axes,
                    tokens="tokens" in self.axes,
                    layers="layers" in self.axes,
                )
            self._fixed_flops_cache[ddim_steps] = float(total)
        return self._fixed_flops_cache[ddim_steps]

    # -- gates ----------------------------------------------------------------------------
    def _key_and_cue(self, V, action_delta, cache: CacheState | None, use_cache: bool):
        """The cache key (None when the cache axis is off), the router's cue and the probe."""
        rc = self.router_config
        if self.method == "visual-similarity-cache":
            norm = torch.zeros(V.shape[0], 1, device=V.device)
        else:
            norm = delta_proxy(action_delta)
        if not use_cache:
            q = quantize_delta_norm(norm.reshape(-1), rc.delta_bins, rc.delta_max_norm)
            return None, cache_cue(q, rc.delta_bins, None, None, None, None, None), None, None, None
        v_bar = vision_pool(V)
        key = cache_key(
            norm,
            v_bar,
            self.hash_proj,
            num_bins=rc.delta_bins,
            max_norm=rc.delta_max_norm,
            center=self.hash_center,
            scale=self.hash_scale,
        )
        hit, z_hit, slot = (None, None, None)
        if cache is not None:
            hit, z_hit, slot = cache_lookup(cache.z, cache.key, cache.valid, key)
        if self.router is None:  # the visual-similarity cache has no router to feed
            return key, None, hit, z_hit, slot
        cue = cache_cue(
            key[:, 0],
            rc.delta_bins,
            None if cache is None else cache.valid,
            None if cache is None else cache.age,
            None if cache is None else cache.hits,
            None if cache is None else cache.requests,
            hit,
        )
        return key, cue, hit, z_hit, slot

    # -- the backbone -------------------------------------------------------------------
    def backbone_z(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_mask: torch.Tensor | None,
        layer_mask: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Compacted (``token_mask``), layer-gated (``layer_mask``) backbone; returns ``z`` and
        the tokens in the sequence per sample ``[B]`` (for FLOPs)."""
        t = self.teacher
        n_text = E.shape[1]
        if token_mask is not None:
            packed = compact(V, token_mask)
            positions = rope_align(packed.index, packed.n_orig, n_text)
            tokens, positions, kpm = t.assemble(packed.tokens, E, text_mask, proprio, positions)
            if packed.valid is not None:
                pad = torch.ones_like(tokens[..., 0], dtype=torch.bool)
                pad[:, : packed.valid.shape[1]] = packed.valid
                kpm = pad if kpm is None else kpm & pad
        else:
            tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
        angles = t.backbone.rope(positions, tokens.dtype)
        h = run_gated_blocks(t.backbone.blocks, tokens, angles, kpm, layer_mask)
        n_tok = torch.full((V.shape[0],), tokens.shape[1], device=V.device)
        if kpm is not None:
            n_tok = kpm.sum(-1)
        return t.backbone.ln_f(h[:, -1]), n_tok

    def fastv_z(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        proprio: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """FastV-style: ``fastv_layer`` full layers, rank by the last token's attention in the
        next layer, then the rest on the kept vision tokens. Returns ``(z, keep mask, scores)``."""
        t = self.teacher
        n_v = V.shape[1]
        tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
        b = tokens.shape[0]
        angles = t.backbone.rope(positions, tokens.dtype)
        if angles.cos.shape[0] != b:
            angles = RopeAngles(angles.cos.expand(b, -1, -1, -1), angles.sin.expand(b, -1, -1, -1))
        blocks = t.backbone.blocks
        h = tokens
        for block in blocks[: self.fastv_layer]:
            h = block(h, angles, kpm)
        h, attn = block_with_last_attention(blocks[self.fastv_layer], h, angles, kpm)
        keep = fastv_keep(attn, n_v, self.keep_ratio)
        rest = torch.ones(b, h.shape[1] - n_v, dtype=torch.bool, device=h.device)
        packed = compact(h, torch.cat((keep, rest), dim=1))
        idx = packed.index  # [B, S'] same count for all rows
        h = packed.tokens
        gather = idx[:, None, :, None].expand(-1, 1, -1, angles.cos.shape[-1])
        angles = RopeAngles(angles.cos.gather(2, gather), angles.sin.gather(2, gather))
        kpm = None if kpm is None else kpm.gather(1, idx)
        for block in blocks[self.fastv_layer + 1 :]:
            h = block(h, angles, kpm)
        scores = attn[:, :n_v] / attn[:, :n_v].amax(-1, keepdim=True).clamp_min(1e-12)
        return t.backbone.ln_f(h[:, -1]), keep, scores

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
        angles = t.backbone.rope(positions, tokens.dtype)
        h = run_gated_blocks(
            t.backbone.blocks, tokens, angles, kpm, layer_alpha, soft=layer_alpha is not None
        )
        return t.backbone.ln_f(h[:, -1])

    # -- one control step ---------------------------------------------------------------
    @torch.no_grad()
    def step(
        self,
        pixels: torch.Tensor,
        proprio: torch.Tensor,
        task_id: torch.Tensor,
        *,
        prev_action: torch.Tensor,
        action_delta: torch.Tensor,
        step_count: torch.Tensor,
        cache: CacheState | None = None,
        generator: torch.Generator | None = None,
        ddim_steps: int | None = None,
    ) -> RoutedStep:
        """Algorithm 1 for a batch of envs (see the module docstring); ``cache`` is required when
        the cache axis is on."""
        t, cfg = self.teacher, self.config
        b, n_v, L = pixels.shape[0], cfg.n_vision, cfg.n_layers
        dev = pixels.device
        use_cache = "cache" in self.axes
        use_tokens = "tokens" in self.axes
        use_layers = "layers" in self.axes
        if use_cache and cache is None:
            raise ValueError(
                "the cache axis is on but no cache state was given: add "
                "CognitionCacheTransform(slots, feature_dim) to the env"
            )
        V = t.encode_vision(pixels)
        E, text_mask = t.embed_text(task_id)
        flops = torch.full((b,), self._fixed_flops(ddim_steps), device=dev, dtype=torch.float64)

        key = cue = hit = z_hit = slot = None
        if use_cache or (self.router is not None and self.axes):
            key, cue, hit, z_hit, slot = self._key_and_cue(V, action_delta, cache, use_cache)
        p_cache = token_scores = layer_probs = None
        if self.router is not None and self.axes:
            out = self.router(
                V,
                E,
                text_mask,
                prev_action,
                step_count,
                cue,
                cache=use_cache,
                tokens=use_tokens,
                layers=use_layers,
            )
            p_cache, token_scores, layer_probs = out.p_cache, out.token_scores, out.layer_probs
        if use_cache and p_cache is None:  # visual-similarity cache: always request
            p_cache = torch.ones(b, 1, device=dev)

        request = torch.zeros(b, dtype=torch.bool, device=dev)
        if use_cache and self.tau_cache < 1.0:  # DESIGN.md: tau_cache = 1.0 disables reuse
            request = p_cache.reshape(-1) >= self.tau_cache
            hit = hit & request
        else:
            hit = torch.zeros(b, dtype=torch.bool, device=dev)

        token_mask = torch.ones(b, n_v, dtype=torch.bool, device=dev)
        layer_mask = torch.ones(b, L, dtype=torch.bool, device=dev)
        z = torch.zeros(b, cfg.d_model, device=dev, dtype=V.dtype)
        miss = (~hit).nonzero().reshape(-1)
        if miss.numel():
            Vm, Em = V[miss], E[miss]
            mm = None if text_mask is None else text_mask[miss]
            pm = proprio[miss]
            tmask = lmask = None
            if use_tokens and self.method != "fastv-style":
                tmask = topk_mask(token_scores[miss], self.keep_ratio)
            if use_layers:
                if self.method == "static-layer-drop":
                    lmask = self.static_layer_mask.expand(miss.numel(), L)
                else:
                    lmask = bin_gate(
                        layer_probs[miss],
                        self.layer_threshold,
                        max_skip=self.max_layers_skipped,
                        num_skip=self.num_layers_skipped,
                    )
            if self.method == "fastv-style" and use_tokens:
                zm, tmask, scores = self.fastv_z(Vm, Em, mm, pm)
                token_scores = torch.ones(b, n_v, device=dev)
                token_scores[miss] = scores
                k = tmask.sum(-1)
                n_txt = mm.sum(-1) if mm is not None else torch.full_like(k, Em.shape[1])
                s_full = n_v + n_txt + 2
                full = backbone_layer_flops(s_full.double(), cfg.d_model, cfg.mlp_ratio)
                bb = (self.fastv_layer + 1) * full
                bb += 2 * s_full.double() * cfg.d_model  # the extra attention-score row
                rest = L - 1 - self.fastv_layer
                bb += rest * backbone_layer_flops(
                    (k + s_full - n_v).double(), cfg.d_model, cfg.mlp_ratio
                )
            else:
                zm, n_tok = self.backbone_z(Vm, Em, mm, pm, tmask, lmask)
                per_layer = backbone_layer_flops(n_tok.double(), cfg.d_model, cfg.mlp_ratio)
                runs = L if lmask is None else lmask.sum(-1)
                bb = per_layer * runs
            z[miss] = zm
            flops[miss] += bb.to(flops.dtype)
            if tmask is not None:
                token_mask[miss] = tmask
            if lmask is not None:
                layer_mask[miss] = lmask
        if bool(hit.any()):
            z[hit] = z_hit[hit].to(z.dtype)
            flops[hit] -= 2 * cfg.proprio_dim * cfg.d_model  # the proprio token was not built
            token_mask[hit] = False
            layer_mask[hit] = False

        new_cache = None
        if use_cache:
            new_z, new_key, new_valid, new_age = cache_update(
                cache.z,
                cache.key,
                cache.valid,
                cache.age,
                key,
                z,
                hit_slot=torch.where(hit, slot, torch.full_like(slot, -1)),
                write=request & ~hit,
            )
            new_cache = CacheState(
                new_z,
                new_key,
                new_valid,
                new_age,
                cache.hits + hit[:, None].long(),
                cache.requests + request[:, None].long(),
            )

        chunk = t.sample_actions(z, generator=generator, steps=ddim_steps)
        ones = torch.ones
        return RoutedStep(
            chunk=chunk,
            z=z,
            p_cache=p_cache if p_cache is not None else torch.zeros(b, 1, device=dev),
            token_scores=token_scores if token_scores is not None else ones(b, n_v, device=dev),
            layer_probs=layer_probs if layer_probs is not None else ones(b, L, device=dev),
            request=request[:, None],
            hit=hit[:, None],
            token_mask=token_mask,
            layer_mask=layer_mask,
            flops=flops[:, None].float(),
            cache=new_cache,
        )
