"""The dense VLA and its parts, one concept per module (nanoGPT style).

- :mod:`~ac2vla_rl.models.config`: :class:`VLAConfig`, the documented defaults and their cost;
- :mod:`~ac2vla_rl.models.vision`: :class:`VisionEncoder` (patch tokens, 2-D position embeddings);
- :mod:`~ac2vla_rl.models.text`: :class:`TextEmbedder`, :func:`embed_instructions`;
- :mod:`~ac2vla_rl.models.rope`: :func:`rope_angles`, :func:`apply_rope`, :func:`default_positions`;
- :mod:`~ac2vla_rl.models.backbone`: :class:`Block`, :class:`Backbone`;
- :mod:`~ac2vla_rl.models.action_head`: :class:`DiT`, :class:`DiffusionActionHead`;
- :mod:`~ac2vla_rl.models.ensemble`: :class:`AdaptiveEnsembler`;
- :mod:`~ac2vla_rl.models.vla`: :class:`DenseVLA`;
- :mod:`~ac2vla_rl.models.flops`: analytic and measured FLOPs per dense and routed step;
- :mod:`~ac2vla_rl.models.checkpoint`: one atomic save/load pair for every checkpoint kind;
- :mod:`~ac2vla_rl.models.routing`: :class:`RoutingConfig`, the routing options;
- :mod:`~ac2vla_rl.models.router`, :mod:`~ac2vla_rl.models.compaction`,
  :mod:`~ac2vla_rl.models.layer_skip`, :mod:`~ac2vla_rl.models.cache`: the router and the
  operators of Algorithm 1;
- :mod:`~ac2vla_rl.models.methods`: the routing methods' gates (AC², visual-only, FastV-style,
  visual-similarity cache, static layer drop);
- :mod:`~ac2vla_rl.models.routed`: :class:`RoutedVLA`, Algorithm 1 over the frozen teacher;
- :mod:`~ac2vla_rl.models.routable`: :class:`RoutableVLA`, :class:`RoutableBackbone`, the seam
  routing uses (``docs/bring-your-own-backbone.md``);
- :mod:`~ac2vla_rl.models.executor`: :func:`run_backbone`, the one place a backbone runs;
- :mod:`~ac2vla_rl.models.hf_llama` (the ``[hf]`` extra, not imported here): a Hugging Face
  Llama as the backbone.

Examples:
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig, dense_step_flops
    >>> cfg = VLAConfig()
    >>> split = dense_step_flops(cfg)
    >>> split["backbone"] / split["total"] > 0.85
    True
"""

from ac2vla_rl.models.action_head import DiffusionActionHead, DiT
from ac2vla_rl.models.backbone import Backbone, Block
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.ensemble import AdaptiveEnsembler
from ac2vla_rl.models.executor import run_backbone
from ac2vla_rl.models.flops import (
    backbone_flops,
    dense_step_flops,
    head_flops,
    measure_flops,
    vision_flops,
)
from ac2vla_rl.models.rope import RopeAngles, apply_rope, default_positions, rope_angles
from ac2vla_rl.models.routable import RoutableBackbone, RoutableVLA, check_routable
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.models.text import TextEmbedder, embed_instructions
from ac2vla_rl.models.vision import VisionEncoder
from ac2vla_rl.models.vla import (
    DenseVLA,
    check_token_drop,
    random_token_mask,
    registered_instructions,
)

__all__ = [
    "AdaptiveEnsembler",
    "Backbone",
    "Block",
    "DenseVLA",
    "DiT",
    "DiffusionActionHead",
    "RopeAngles",
    "RoutableBackbone",
    "RoutableVLA",
    "RoutedVLA",
    "RoutingConfig",
    "TextEmbedder",
    "VLAConfig",
    "VisionEncoder",
    "apply_rope",
    "backbone_flops",
    "check_routable",
    "check_token_drop",
    "default_positions",
    "dense_step_flops",
    "embed_instructions",
    "head_flops",
    "measure_flops",
    "random_token_mask",
    "registered_instructions",
    "rope_angles",
    "run_backbone",
    "vision_flops",
]
