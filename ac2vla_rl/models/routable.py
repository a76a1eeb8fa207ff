"""The seam: what routing needs from a VLA, and nothing more.

Two small interfaces (:class:`typing.Protocol`, checked at run time with ``isinstance``):

- :class:`RoutableBackbone`, the transformer: the position encoding of (possibly compacted)
  token positions, one block at a time on a sequence with a key mask, optional key weights or
  the last token's score row, the readout of ``z``, and an analytic cost per block and token.
  The executor (:func:`~ac2vla_rl.models.executor.run_backbone`) runs it: every routed,
  compacted, layer-skipped or relaxed backbone pass goes through it.
- :class:`RoutableVLA`, the policy around it: tokenize (vision tokens on their grid,
  instruction tokens with their mask, the proprio and readout tokens, assembled with their
  RoPE positions), decode actions from ``z``, and the cost of the parts outside the backbone
  (``config``: the vision grid, the widths, the chunk).

:class:`~ac2vla_rl.models.vla.DenseVLA` implements :class:`RoutableVLA` with our own
:class:`~ac2vla_rl.models.backbone.Backbone`, or with any :class:`RoutableBackbone` passed as
``DenseVLA(config, backbone=...)``: :class:`~ac2vla_rl.models.hf_llama.LlamaBackbone` wraps a
Hugging Face ``LlamaModel`` that way. :class:`~ac2vla_rl.models.routed.RoutedVLA`, the methods'
gate sources, the compiled path and the distillation student use only these two interfaces.
``docs/bring-your-own-backbone.md`` walks through adding one.

Examples:
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> from ac2vla_rl.models.routable import RoutableBackbone, RoutableVLA
    >>> vla = DenseVLA(VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2))
    >>> isinstance(vla, RoutableVLA), isinstance(vla.backbone, RoutableBackbone)
    (True, True)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch

__all__ = ["RoutableBackbone", "RoutableVLA", "check_routable"]


@runtime_checkable
class RoutableBackbone(Protocol):
    """A transformer the executor can route.

    ``blocks[l](h, angles, mask)`` runs block ``l`` (``h`` ``[B, S, d]``; ``angles`` what
    :meth:`rope` returns: an object with ``cos``/``sin`` ``[B or 1, 1, S, *]`` and
    ``index(idx)``, so a compaction can gather each kept token's own coordinate; ``mask`` bool
    ``[B, S]`` (True: may be attended to), a float bias ``[B, S]``, or None). Blocks are
    batch-independent: sample ``b``'s output depends on sample ``b``'s inputs only, so a layer
    can run on a sub-batch.
    """

    blocks: Sequence[Callable[..., torch.Tensor]]

    @property
    def n_layers(self) -> int:
        """The number of blocks ``L``."""
        ...

    def rope(self, positions: torch.Tensor, dtype: torch.dtype = torch.float32) -> Any:
        """The position encoding of integer ``positions`` ``[B, S]`` or ``[S]``."""
        ...

    def run_block(
        self,
        layer: int,
        h: torch.Tensor,
        angles: Any,
        mask: torch.Tensor | None,
        *,
        key_weights: torch.Tensor | None = None,
        last_scores: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Block ``layer``; with ``key_weights`` ``[B, S]`` each key's softmax weight is
        scaled (differentiably; replaces ``mask``); with ``last_scores`` also the last token's
        attention weights ``[B, S]`` (head mean)."""
        ...

    def readout(self, h: torch.Tensor) -> torch.Tensor:
        """``z`` ``[B, d]`` from the hidden states ``[B, S, d]`` (the last token's, normed)."""
        ...

    def block_flops(self, n_tokens: torch.Tensor) -> torch.Tensor:
        """One block's analytic FLOPs per sample on ``n_tokens`` ``[B]`` tokens (float64)."""
        ...


@runtime_checkable
class RoutableVLA(Protocol):
    """A VLA the routed step can drive (:class:`~ac2vla_rl.models.routed.RoutedVLA`).

    ``config`` is a :class:`~ac2vla_rl.models.config.VLAConfig` (the vision grid ``n_vision`` /
    ``grid``, ``d_model``, ``n_layers``, the chunk and the widths the cost model reads);
    ``backbone`` a :class:`RoutableBackbone`. The sequence is
    ``[vision (N_v), text, proprio, readout]``; ``z`` is the readout token's final state.
    """

    config: Any
    backbone: RoutableBackbone
    #: the diffusion action head (:class:`~ac2vla_rl.models.action_head.DiffusionActionHead`):
    #: :meth:`sample_actions` decodes with it, and action-guided distillation compares its
    #: noise predictions under the teacher's and the student's ``z``
    head: Any

    def encode_vision(self, pixels: torch.Tensor, *, traced: bool = False) -> torch.Tensor:
        """``pixels`` uint8 ``[B, 3, H, W]`` -> vision tokens ``[B, N_v, d]`` in grid order
        (``traced``: a form free of host synchronisation, for compiled graphs)."""
        ...

    def embed_text(
        self, task_id: torch.Tensor, *, checked: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``task_id`` ``[B, 1]`` -> instruction tokens ``[B, T, d]`` and their mask ``[B, T]``
        (``checked=False``: ids already validated)."""
        ...

    def vision_center(self) -> torch.Tensor:
        """The constant part of the pooled vision feature ``[d]`` (the cache hash's default
        centre before calibration)."""
        ...

    def embed_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        """``proprio`` ``[B, P]`` -> the proprio token ``[B, 1, d]``."""
        ...

    def readout_token(self, batch: int) -> torch.Tensor:
        """The learned readout (cognition) token ``[batch, 1, d]``."""
        ...

    def assemble(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        mask: torch.Tensor | None,
        proprio: torch.Tensor,
        positions: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The backbone input ``(tokens, positions, key mask or None)``."""
        ...

    def inference_blocks(self) -> Sequence[Callable[..., torch.Tensor]]:
        """The block callables inference runs (compiled ones where compiled)."""
        ...

    def sample_actions(
        self,
        z: torch.Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
    ) -> torch.Tensor:
        """Decode action chunks ``[B, H+1, A]`` from ``z``."""
        ...


def check_routable(vla: Any) -> None:
    """Raise ``TypeError`` naming what is missing unless ``vla`` is a :class:`RoutableVLA` whose
    ``backbone`` is a :class:`RoutableBackbone`.

    Examples:
        >>> from ac2vla_rl.models.routable import check_routable
        >>> check_routable(object())
        Traceback (most recent call last):
        ...
        TypeError: object is not a RoutableVLA: it lacks config, backbone, ...
    """
    for proto, obj, what in (
        (RoutableVLA, vla, type(vla).__name__),
        (RoutableBackbone, getattr(vla, "backbone", None), "its backbone"),
    ):
        if not isinstance(obj, proto):
            names = [n for n in _members(proto) if not hasattr(obj, n)]
            raise TypeError(
                f"{what} is not a {proto.__name__}: it lacks {', '.join(names[:2])}, ..."
                if len(names) > 2
                else f"{what} is not a {proto.__name__}: it lacks {', '.join(names)}"
            )


def _members(proto: type) -> list[str]:
    """The attribute and method names a protocol requires, in definition order."""
    names = list(getattr(proto, "__annotations__", {}))
    names += [n for n in vars(proto) if not n.startswith("_") and callable(vars(proto)[n])]
    names += [n for n, v in vars(proto).items() if isinstance(v, property)]
    return list(dict.fromkeys(names))
