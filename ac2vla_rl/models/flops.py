"""FLOPs of a dense step: an analytic estimate (nanoGPT style) and a ``FlopCounterMode`` helper.

FLOPs are 2 per multiply-add and cover the matrix products (linear layers, the patch
convolution, attention scores and values): what ``torch.utils.flop_counter.FlopCounterMode``
counts. Element-wise work (norms, activations, RoPE, residuals) is left out of both.

Per sample, with ``S`` tokens, width ``d``, MLP ratio ``r``:

- backbone layer: ``2 S d^2 (4 + 2 r)`` (qkv, output projection, MLP) ``+ 4 S^2 d`` (attention);
- vision: ``2 N_v (3 p^2) d`` (patch convolution), plus ``2 N_v d (k^2 + d)`` per
  token-mixing block (``vision_mixer``);
- other: ``2 T_max d_text d`` (text projection of every slot) ``+ 2 P d`` (proprio projection);
- routed step: the gated backbone (:func:`gated_backbone_flops`), FastV-style's two-stage
  backbone (:func:`fastv_backbone_flops`), the cache key's hash (:func:`hash_flops`) and the
  proprio token a cache hit does not build (:func:`proprio_token_flops`);
- head (DiT width ``w``, ``L_h`` blocks, ``K`` DDIM steps, chunk ``C``): per pass
  ``2 C A w + L_h (2 C w^2 (4 + 2 r) + 4 C^2 w) + 2 C w A``, plus the conditioning
  ``2 d w`` (once), ``K * 4 w^2`` (timestep MLP, shared by the batch) and
  ``K * 2 w (6 L_h + 2) w`` (adaLN modulations).

Examples:
    >>> from ac2vla_rl.models import VLAConfig, dense_step_flops
    >>> split = dense_step_flops(VLAConfig())
    >>> sorted(split)
    ['backbone', 'head', 'other', 'total', 'vision']
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from ac2vla_rl.models.config import VLAConfig

__all__ = [
    "backbone_flops",
    "backbone_layer_flops",
    "dense_step_flops",
    "fastv_backbone_flops",
    "gated_backbone_flops",
    "hash_flops",
    "head_flops",
    "measure_flops",
    "other_flops",
    "proprio_token_flops",
    "vision_flops",
]


def backbone_layer_flops(n_tokens: int, d: int, mlp_ratio: int = 4) -> int:
    """One block on one sample of ``n_tokens`` tokens."""
    return 2 * n_tokens * d * d * (4 + 2 * mlp_ratio) + 4 * n_tokens * n_tokens * d


def backbone_flops(
    config: VLAConfig, n_tokens: int | None = None, n_layers: int | None = None, batch: int = 1
) -> int:
    """``n_layers`` blocks (all by default) on ``batch`` samples of ``n_tokens`` (``seq_len``)."""
    s = config.seq_len if n_tokens is None else n_tokens
    layers = config.n_layers if n_layers is None else n_layers
    return batch * layers * backbone_layer_flops(s, config.d_model, config.mlp_ratio)


def vision_flops(config: VLAConfig, batch: int = 1) -> int:
    """The patch embedding and the token-mixing blocks (``vision_mixer``: a depthwise
    ``k x k`` convolution and a ``d x d`` projection each)."""
    n, d = config.n_vision, config.d_model
    mixer = config.vision_mixer * 2 * n * d * (config.vision_mixer_kernel**2 + d)
    return batch * (2 * n * 3 * config.patch_size**2 * d + mixer)


def other_flops(config: VLAConfig, batch: int = 1) -> int:
    """Text projection (all ``max_text_tokens`` slots are projected) and proprio projection."""
    t = config.max_text_tokens
    return batch * 2 * config.d_model * (t * config.text_dim + config.proprio_dim)


def head_flops(config: VLAConfig, batch: int = 1, steps: int | None = None) -> int:
    """DDIM sampling with ``steps`` passes (``ddim_steps``) for ``batch`` samples."""
    k = config.ddim_steps if steps is None else steps
    w, c, a, lh = config.head_width, config.chunk_len, config.action_dim, config.head_layers
    per_pass = 4 * c * a * w + lh * (2 * c * w * w * (4 + 2 * 4) + 4 * c * c * w)
    cond = batch * 2 * config.d_model * w + k * 4 * w * w + batch * k * 2 * w * (6 * lh + 2) * w
    return batch * k * per_pass + cond


def dense_step_flops(
    config: VLAConfig,
    n_text: int | None = None,
    n_vision: int | None = None,
    batch: int = 1,
    steps: int | None = None,
) -> dict[str, int]:
    """Analytic FLOPs of one dense control step, split ``vision/other/backbone/head/total``.

    Args:
        config: model configuration.
        n_text: text tokens in the sequence (``max_text_tokens`` by default; the policy passes
            the unpadded count it runs).
        n_vision: vision tokens in the backbone (``n_vision`` by default; fewer when compacted).
        batch: samples.
        steps: DDIM steps.
    """
    t = config.max_text_tokens if n_text is None else n_text
    nv = config.n_vision if n_vision is None else n_vision
    out = {
        "vision": vision_flops(config, batch),
        "other": other_flops(config, batch),
        "backbone": backbone_flops(config, nv + t + 2, batch=batch),
        "head": head_flops(config, batch, steps),
    }
    out["total"] = sum(out.values())
    return out


# -- the routed step (RoutedVLA.step counts these per sample) --------------------------------
def hash_flops(config: VLAConfig, bits: int) -> int:
    """The cache key's vision hash: the projection of ``v_bar`` onto ``bits`` directions."""
    return 2 * config.d_model * bits


def proprio_token_flops(config: VLAConfig) -> int:
    """The proprio token's projection (not built on a cache hit)."""
    return 2 * config.proprio_dim * config.d_model


def gated_backbone_flops(config: VLAConfig, n_tokens: torch.Tensor, layers_run) -> torch.Tensor:
    """The compacted, layer-gated backbone per sample (float64 ``[B]``): ``layers_run`` layers
    (``[B]`` or an int) on ``n_tokens`` ``[B]`` tokens each."""
    per_layer = backbone_layer_flops(n_tokens.double(), config.d_model, config.mlp_ratio)
    return per_layer * layers_run


def fastv_backbone_flops(
    config: VLAConfig,
    n_text: torch.Tensor,
    kept: torch.Tensor,
    fastv_layer: int,
    block_flops: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """FastV-style backbone per sample (float64 ``[B]``): ``fastv_layer + 1`` full layers (the
    last also computes the cognition token's ``1 x S`` score row), then the remaining layers on
    the ``kept`` ``[B]`` vision tokens and the ``n_text`` ``[B]`` text, proprio and cognition
    tokens. ``block_flops(n_tokens)``: one block's cost (the backbone's own model, e.g.
    :meth:`~ac2vla_rl.models.backbone.Backbone.block_flops`; ``config``'s block when None)."""
    n_v, d, r = config.n_vision, config.d_model, config.mlp_ratio
    if block_flops is None:

        def block_flops(n: torch.Tensor) -> torch.Tensor:
            return backbone_layer_flops(n.double(), d, r)

    s_full = n_v + n_text + 2
    full = block_flops(s_full)
    flops = (fastv_layer + 1) * full
    flops += 2 * s_full.double() * d  # the extra attention-score row
    rest = config.n_layers - 1 - fastv_layer
    flops += rest * block_flops(kept + s_full - n_v)
    return flops


def measure_flops(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> int:
    """Total FLOPs ``FlopCounterMode`` counts while running ``fn(*args, **kwargs)``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import measure_flops
        >>> measure_flops(torch.mm, torch.ones(2, 3), torch.ones(3, 4))
        48
    """
    with FlopCounterMode(display=False) as counter:
        fn(*args, **kwargs)
    return int(counter.get_total_flops())
