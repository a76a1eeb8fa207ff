"""A Hugging Face Llama as the routable backbone (the optional ``[hf]`` extra).

OpenVLA and CogACT run a Llama-2 decoder between their vision tokens and their action head.
:class:`LlamaBackbone` makes a ``transformers`` ``LlamaModel`` routable through
:class:`~ac2vla_rl.models.routable.RoutableBackbone`, so the routed step
(:class:`~ac2vla_rl.models.routed.RoutedVLA`), the compiled path's block graphs and the
distillation student run it with no other change:

- positions: ``rope`` calls the model's own ``LlamaRotaryEmbedding`` on the given position
  ids, so a compacted sequence keeps each token's original rotary coordinate (``RoPEAlign``);
- a layer the router skips is not called (the executor runs the others as sub-batches);
- attention: the model's configured implementation (``sdpa`` by default) under one explicit
  additive mask per call, causal (Llama's) with the key-padding mask and any attention bias
  (the proportional-attention cell bias) added; with key weights (the distillation student's
  relaxed pruning) or the last token's score row (FastV) the same projections run in a
  written-out attention, the only way to weigh keys differentiably or read the weights;
- ``z``: the model's final ``RMSNorm`` on the last (readout) token;
- cost: the analytic FLOPs of a block from the ``LlamaConfig`` (grouped-query projections,
  SwiGLU MLP, the ``S x S`` attention products).

:func:`llama_vla` builds a whole VLA around a ``LlamaModel``: our vision patch encoder, the
instruction table, the proprio and readout tokens and the DiT action head at the Llama's width
(:class:`~ac2vla_rl.models.vla.DenseVLA` with ``backbone=LlamaBackbone(model)``). No weights
can be downloaded here, so the tests and ``examples/route_hf_llama.py`` use tiny random
configurations; with a checkpoint, pass its ``LlamaModel`` (e.g.
``LlamaForCausalLM.from_pretrained(...).model``).

Examples:
    >>> import torch
    >>> from transformers import LlamaConfig
    >>> from ac2vla_rl.models.hf_llama import llama_vla
    >>> cfg = LlamaConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=2,
    ...                   num_attention_heads=4, num_key_value_heads=2, vocab_size=8)
    >>> vla = llama_vla(cfg, seed=0)
    >>> z = vla.forward_z(torch.zeros(1, 3, 84, 84, dtype=torch.uint8), torch.zeros(1, 9),
    ...                   torch.tensor([[0]]))
    >>> z.shape, vla.sample_actions(z, torch.Generator().manual_seed(0)).shape
    (torch.Size([1, 64]), torch.Size([1, 16, 7]))
"""

from __future__ import annotations

from functools import partial
from typing import Any

import torch
from torch import nn

try:
    from transformers import LlamaConfig, LlamaModel
    from transformers.models.llama.modeling_llama import apply_rotary_pos_emb, repeat_kv
except ImportError as err:  # pragma: no cover - the optional extra is missing
    raise ImportError(
        "ac2vla_rl.models.hf_llama needs transformers: pip install -e '.[hf]'"
    ) from err

from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.rope import RopeAngles
from ac2vla_rl.models.vla import DenseVLA

__all__ = ["LlamaBackbone", "LlamaBlock", "llama_flops", "llama_vla", "vla_config_for"]


def llama_flops(config: LlamaConfig, n_tokens: torch.Tensor) -> torch.Tensor:
    """One Llama decoder layer's analytic FLOPs per sample on ``n_tokens`` ``[B]`` tokens
    (float64): the ``q``/``k``/``v``/``o`` projections (grouped-query: ``k``/``v`` at
    ``num_key_value_heads``), the SwiGLU MLP (three matrices) and the two ``S x S`` attention
    products, 2 FLOPs per multiply-add (what ``FlopCounterMode`` counts).

    Examples:
        >>> import torch
        >>> from transformers import LlamaConfig
        >>> from ac2vla_rl.models.hf_llama import llama_flops
        >>> cfg = LlamaConfig(hidden_size=64, intermediate_size=128, num_attention_heads=4,
        ...                   num_key_value_heads=2)
        >>> int(llama_flops(cfg, torch.tensor([10]))[0])
        417280
    """
    s = n_tokens.double()
    d, ff = config.hidden_size, config.intermediate_size
    hd = getattr(config, "head_dim", None) or d // config.num_attention_heads
    q_dim, kv_dim = config.num_attention_heads * hd, config.num_key_value_heads * hd
    per_token = 2 * d * (2 * q_dim + 2 * kv_dim) + 2 * 3 * d * ff
    return s * per_token + 4 * s * s * q_dim


class LlamaBlock:
    """One ``LlamaDecoderLayer`` as a block callable ``block(h, angles, mask)`` (not a module:
    the layer stays registered once, in the ``LlamaModel``).

    ``mask``: bool ``[B, S]`` (True: may be attended to), a float bias ``[B, S]`` (``-inf``:
    not attended to), or None; with ``causal`` Llama's causal mask is added."""

    def __init__(self, layer: nn.Module, causal: bool = True):
        self.layer = layer
        self.causal = causal

    def attention_mask(self, h: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor | None:
        """The additive mask ``[B or 1, 1, S, S]`` of ``mask`` and the causal pattern."""
        s, dtype = h.shape[1], h.dtype
        neg = torch.finfo(dtype).min
        out = None
        if mask is not None:
            if mask.dtype == torch.bool:
                keys = torch.zeros(mask.shape, dtype=dtype, device=h.device)
                keys = keys.masked_fill(~mask, neg)
            else:
                keys = mask.to(dtype).clamp_min(neg)
            out = keys[:, None, None, :]
        if self.causal:
            tri = torch.ones(s, s, dtype=torch.bool, device=h.device).tril()
            causal = torch.zeros(s, s, dtype=dtype, device=h.device).masked_fill(~tri, neg)
            out = causal[None, None] if out is None else (out + causal).clamp_min(neg)
        return out

    def __call__(self, h: torch.Tensor, angles: RopeAngles, mask: torch.Tensor | None):
        emb = (angles.cos[:, 0], angles.sin[:, 0])
        out = self.layer(h, attention_mask=self.attention_mask(h, mask), position_embeddings=emb)
        return out[0] if isinstance(out, tuple) else out  # transformers < 4.54: a tuple

    def written_out(
        self,
        h: torch.Tensor,
        angles: RopeAngles,
        mask: torch.Tensor | None,
        key_weights: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The layer with its attention written out: each key's softmax term scaled by
        ``key_weights`` ``[B, S]`` (differentiable; replaces ``mask``) when given. Returns the
        hidden states and the last token's attention ``[B, S]`` (head mean)."""
        layer = self.layer
        attn = layer.self_attn
        x = layer.input_layernorm(h)
        b, s, _ = x.shape
        shape = (b, s, -1, attn.head_dim)
        q = attn.q_proj(x).view(shape).transpose(1, 2)
        k = attn.k_proj(x).view(shape).transpose(1, 2)
        v = attn.v_proj(x).view(shape).transpose(1, 2)
        q, k = apply_rotary_pos_emb(q, k, angles.cos[:, 0], angles.sin[:, 0])
        k, v = repeat_kv(k, attn.num_key_value_groups), repeat_kv(v, attn.num_key_value_groups)
        scores = (q @ k.transpose(-1, -2)) * attn.scaling
        add = self.attention_mask(h, None if key_weights is not None else mask)
        if add is not None:
            scores = scores + add
        e = torch.exp(scores - scores.amax(-1, keepdim=True).detach())
        if key_weights is not None:
            e = e * key_weights.to(e.dtype)[:, None, None, :]
        w = e / e.sum(-1, keepdim=True).clamp_min(1e-30)
        out = attn.o_proj((w @ v).transpose(1, 2).reshape(b, s, -1))
        h = h + out
        h = h + layer.mlp(layer.post_attention_layernorm(h))
        return h, w[:, :, -1].mean(1)


class LlamaBackbone(nn.Module):
    """A ``transformers`` ``LlamaModel`` as a
    :class:`~ac2vla_rl.models.routable.RoutableBackbone` (module docstring).

    Args:
        model: the ``LlamaModel`` (its decoder layers, final norm and rotary embedding are
            used; its token embedding is not: the VLA's tokens come in as embeddings).

    Keyword Args:
        causal: Llama's causal attention (True, as OpenVLA runs it); False attends both ways.

    Examples:
        >>> import torch
        >>> from transformers import LlamaConfig, LlamaModel
        >>> from ac2vla_rl.models.executor import run_backbone
        >>> from ac2vla_rl.models.hf_llama import LlamaBackbone
        >>> cfg = LlamaConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=3,
        ...                   num_attention_heads=2, vocab_size=8)
        >>> bb = LlamaBackbone(LlamaModel(cfg))
        >>> run = run_backbone(bb, torch.randn(2, 6, 32), torch.arange(6),
        ...                    layers=torch.tensor([[True, False, True], [True, True, True]]))
        >>> run.z.shape, bb.n_layers
        (torch.Size([2, 32]), 3)
    """

    def __init__(self, model: LlamaModel, *, causal: bool = True):
        super().__init__()
        self.model = model
        self.llama_config = model.config
        self.causal = causal
        self.blocks = list(map(partial(LlamaBlock, causal=causal), model.layers))

    @property
    def n_layers(self) -> int:
        """The number of decoder layers."""
        return len(self.model.layers)

    def rope(self, positions: torch.Tensor, dtype: torch.dtype = torch.float32) -> RopeAngles:
        """The model's rotary ``cos``/``sin`` of ``positions`` ``[B, S]`` or ``[S]``, as
        ``[B or 1, 1, S, head_dim]`` (what a compaction gathers)."""
        pos = positions if positions.dim() == 2 else positions[None]
        probe = torch.zeros((), dtype=dtype, device=pos.device)
        cos, sin = self.model.rotary_emb(probe, pos)
        return RopeAngles(cos[:, None], sin[:, None])

    def run_block(
        self,
        layer: int,
        h: torch.Tensor,
        angles: RopeAngles,
        mask: torch.Tensor | None,
        *,
        key_weights: torch.Tensor | None = None,
        last_scores: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Decoder layer ``layer`` (the protocol's contract)."""
        block = self.blocks[layer]
        if key_weights is None and not last_scores:
            return block(h, angles, mask)
        out, scores = block.written_out(h, angles, mask, key_weights)
        return (out, scores) if last_scores else out

    def readout(self, h: torch.Tensor) -> torch.Tensor:
        """The final ``RMSNorm`` of the last (readout) token: ``z`` ``[B, d]``."""
        return self.model.norm(h[:, -1])

    def block_flops(self, n_tokens: torch.Tensor) -> torch.Tensor:
        """:func:`llama_flops` of this model's config."""
        return llama_flops(self.llama_config, n_tokens)

    def forward(
        self, tokens: torch.Tensor, positions: torch.Tensor, key_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``z`` of the sequence (every layer): :func:`~ac2vla_rl.models.executor.run_backbone`."""
        from ac2vla_rl.models.executor import run_backbone

        return run_backbone(self, tokens, positions, key_mask).z


def vla_config_for(config: LlamaConfig, **overrides: Any) -> VLAConfig:
    """The :class:`~ac2vla_rl.models.config.VLAConfig` of a VLA around a Llama of ``config``:
    its width, heads and depth, the instruction tokens from the offline hashed table (no text
    model), and ``overrides`` (vision, head and chunk options)."""
    base = {
        "d_model": config.hidden_size,
        "n_heads": config.num_attention_heads,
        "n_layers": config.num_hidden_layers,
        "text_encoder": "hashed",
        "head_width": min(config.hidden_size, 128),
        "head_heads": 2,
    }
    return VLAConfig(**{**base, **overrides})


def llama_vla(
    config: LlamaConfig | None = None,
    *,
    model: LlamaModel | None = None,
    causal: bool = True,
    seed: int | None = None,
    attn_implementation: str = "sdpa",
    **overrides: Any,
) -> DenseVLA:
    """A :class:`~ac2vla_rl.models.vla.DenseVLA` whose backbone is a Llama: ``model`` (a
    ``LlamaModel``), or a new random one of ``config`` (seeded with ``seed``). ``overrides`` go
    to :func:`vla_config_for`."""
    if model is None:
        if config is None:
            raise ValueError("llama_vla needs a LlamaConfig or a LlamaModel")
        config._attn_implementation = attn_implementation
        if seed is not None:
            torch.manual_seed(seed)
        model = LlamaModel(config)
    backbone = LlamaBackbone(model, causal=causal)
    return DenseVLA(vla_config_for(model.config, **overrides), backbone=backbone)
