"""The dense VLA: vision tokens + instruction tokens + proprio + cognition -> backbone -> DiT head.

Sequence order ``[vision (N_v), text (T_max), proprio (1), cognition (1)]``; ``z_t`` is the
final-norm hidden state of the cognition token (the last one), CogACT's cognition feature, and the
DiT head samples an action chunk ``[B, H+1, A]`` conditioned on it.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
    >>> vla = DenseVLA(cfg)
    >>> pixels = torch.zeros(2, 3, 84, 84, dtype=torch.uint8)
    >>> z = vla.forward_z(pixels, torch.zeros(2, 9), torch.tensor([[0], [3]]))
    >>> z.shape, vla.sample_actions(z, torch.Generator().manual_seed(0)).shape
    (torch.Size([2, 32]), torch.Size([2, 16, 7]))
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from ac2vla_rl.models.action_head import DiffusionActionHead
from ac2vla_rl.models.backbone import Backbone
from ac2vla_rl.models.compaction import cell_key_bias, cell_sizes, compact, rope_align, topk_mask
from ac2vla_rl.models.compiled import CompiledVLA
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.executor import run_backbone
from ac2vla_rl.models.rope import default_positions
from ac2vla_rl.models.routable import RoutableBackbone
from ac2vla_rl.models.text import TextEmbedder
from ac2vla_rl.models.vision import VisionEncoder

__all__ = [
    "TOKEN_KEEP_DRAWS",
    "DenseVLA",
    "check_dense_share",
    "check_feature_match",
    "feature_match_loss",
    "check_layer_drop",
    "content_token_mask",
    "check_token_drop",
    "regularised_rows",
    "random_token_mask",
    "registered_instructions",
    "stochastic_depth_mask",
]

#: how token-drop training draws the kept share: once per step for all its samples, or per sample
TOKEN_KEEP_DRAWS = ("step", "sample")
#: which subsets token-drop training keeps (:meth:`DenseVLA.loss`'s ``token_masks``)
TOKEN_MASK_KINDS = ("random", "content", "mixed")


def check_token_drop(token_drop: float, token_keep: Sequence[float]) -> None:
    """Raise ``ValueError`` unless ``token_drop`` is in [0, 1] and ``token_keep`` is a range
    ``(low, high)`` with ``0 < low <= high <= 1`` (:meth:`DenseVLA.loss`'s token-drop options).

    Examples:
        >>> from ac2vla_rl.models.vla import check_token_drop
        >>> check_token_drop(0.5, (0.3, 0.9))
    """
    if not 0.0 <= token_drop <= 1.0:
        raise ValueError(f"token_drop must be in [0, 1], got {token_drop}")
    keep = list(token_keep)
    if len(keep) != 2 or not 0.0 < keep[0] <= keep[1] <= 1.0:
        raise ValueError(
            f"token_keep must be two shares (low, high) with 0 < low <= high <= 1, got {keep}"
        )


def check_feature_match(feature_match: float) -> None:
    """Raise ``ValueError`` unless ``feature_match`` is a finite weight ``>= 0``.

    Examples:
        >>> from ac2vla_rl.models.vla import check_feature_match
        >>> check_feature_match(1.0)
    """
    if not (math.isfinite(feature_match) and feature_match >= 0.0):
        raise ValueError(f"feature_match must be a finite weight >= 0, got {feature_match}")


def feature_match_loss(z: torch.Tensor, z_dense: torch.Tensor) -> torch.Tensor:
    """Self-distillation of a regularised pass onto the dense one: the squared distance of the
    cognition features ``z`` ``[B, d]`` (tokens or blocks dropped) from the same samples' dense
    ``z_dense`` (detached: the target moves with the network, as in-place distillation's
    does), relative to the dense features' squared norm, ``sum |z - z_d|^2 / sum |z_d|^2``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.vla import feature_match_loss
        >>> z_d = torch.tensor([[3.0, 4.0]])
        >>> round(float(feature_match_loss(torch.tensor([[3.0, 3.0]]), z_d)), 6)
        0.04
    """
    z_dense = z_dense.detach()
    return (z - z_dense).pow(2).sum() / z_dense.pow(2).sum().clamp_min(1e-12)


def _check_loss_options(
    token_drop: float,
    token_keep: Sequence[float],
    token_keep_draw: str,
    layer_drop: float,
    feature_match: float,
) -> None:
    """:meth:`DenseVLA.loss`'s checks of its regulariser options (``ValueError``)."""
    check_token_drop(token_drop, token_keep)
    check_feature_match(feature_match)
    check_layer_drop(layer_drop)
    if token_keep_draw not in TOKEN_KEEP_DRAWS:
        raise ValueError(
            f"token_keep_draw must be one of {TOKEN_KEEP_DRAWS}, got {token_keep_draw!r}"
        )


def check_dense_share(dense_share: float, token_drop: float = 0.0) -> None:
    """Raise ``ValueError`` unless ``dense_share`` is in [0, 1] and, with ``token_drop``, does
    not exceed the batch (the token-dropped samples come first, the dense share last).

    Examples:
        >>> from ac2vla_rl.models.vla import check_dense_share
        >>> check_dense_share(0.3, token_drop=0.5)
    """
    if not 0.0 <= dense_share <= 1.0:
        raise ValueError(f"dense_share must be in [0, 1], got {dense_share}")
    if token_drop + dense_share > 1.0 + 1e-9:
        raise ValueError(
            f"token_drop {token_drop} + dense_share {dense_share} exceeds the batch (1.0): the "
            "token-dropped samples and the dense ones must not overlap"
        )


def regularised_rows(
    batch: int, token_drop: float, dense_share: float = 0.0, dense_rows: int = 0
) -> tuple[int, int]:
    """How :meth:`DenseVLA.loss` splits a batch of ``batch`` samples: ``(n_drop, n_dense)``,
    the first ``n_drop`` on a subset of their tokens, the last ``n_dense`` on every token and
    block (``dense_share`` of the batch, or the ``dense_rows`` given, whichever is more; the
    token-dropout rows stop before ``dense_rows``).

    Example:
        >>> from ac2vla_rl.models.vla import regularised_rows
        >>> regularised_rows(8, 0.5), regularised_rows(8, 0.5, dense_rows=6)
        ((4, 0), (2, 6))
    """
    check_dense_share(dense_share, token_drop)
    if not (isinstance(dense_rows, int) and 0 <= dense_rows <= batch):
        raise ValueError(
            f"dense_rows must be an integer in [0, {batch}] (the batch), got {dense_rows!r}"
        )
    n_drop = round(token_drop * batch)
    if dense_rows:
        n_drop = min(n_drop, batch - dense_rows)
    return n_drop, max(round(dense_share * batch), dense_rows)


def check_layer_drop(layer_drop: float) -> None:
    """Raise ``ValueError`` unless ``layer_drop`` (stochastic depth at the last block) is in
    ``[0, 1)``."""
    if not 0.0 <= layer_drop < 1.0:
        raise ValueError(f"layer_drop must be in [0, 1) (0: off), got {layer_drop}")


def random_token_mask(
    batch: int,
    n_tokens: int,
    keep: float | int | torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A uniformly random keep mask ``[batch, n_tokens]`` bool with ``keep`` (share or count)
    tokens kept per row (:func:`~ac2vla_rl.models.compaction.topk_mask` on uniform scores):
    the token-drop training of :meth:`DenseVLA.loss`. ``keep`` may be a float tensor
    ``[batch]`` of shares, one per row (at least one token each).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.vla import random_token_mask
        >>> random_token_mask(2, 10, 0.4, torch.Generator().manual_seed(0)).sum(-1).tolist()
        [4, 4]
        >>> shares = torch.tensor([0.3, 0.9])
        >>> random_token_mask(2, 10, shares, torch.Generator().manual_seed(0)).sum(-1).tolist()
        [3, 9]
    """
    return _keep_top(torch.rand(batch, n_tokens, generator=generator), keep)


def _keep_top(scores: torch.Tensor, keep: float | int | torch.Tensor) -> torch.Tensor:
    """The top ``keep`` of each row of ``scores`` ``[B, N]``: :func:`topk_mask` for one share or
    count, or ``round(share * N)`` (at least one) per row for a ``[B]`` tensor of shares."""
    if not isinstance(keep, torch.Tensor):
        return topk_mask(scores, keep)
    n = scores.shape[-1]
    k = (keep.reshape(-1) * n).round().long().clamp(1, n).to(scores.device)
    rank = scores.argsort(-1, descending=True).argsort(-1)
    return rank < k[:, None]


#: how :func:`stochastic_depth_mask` spreads ``layer_drop`` over the blocks
LAYER_DROP_SCHEDULES = ("linear", "uniform")


def content_token_mask(
    V: torch.Tensor,
    keep: float | torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A content-correlated keep mask ``[B, N]`` bool: each row keeps the top ``keep`` share
    (a float, or ``[B]`` shares) of its tokens ``V`` ``[B, N, d]`` by their projection onto a
    random direction drawn per row. An untrained router scores tokens so (``<W_v v_i, W_c c>``
    is a projection of ``v_i`` onto ``W_v^T W_c c``), and a trained one by content too: its
    subsets are clumped by appearance (e.g. all of the table), not spread like uniform ones, so
    token-drop training on them teaches the teacher to act from such subsets.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.vla import content_token_mask
        >>> V = torch.arange(10.0)[None, :, None].expand(2, 10, 1)
        >>> m = content_token_mask(V, 0.3, torch.Generator().manual_seed(0))
        >>> m.sum(-1).tolist(), m[0].nonzero().flatten().tolist() in ([0, 1, 2], [7, 8, 9])
        ([3, 3], True)
    """
    direction = torch.randn(V.shape[0], V.shape[-1], 1, generator=generator).to(V)
    return _keep_top((V.detach() @ direction)[..., 0], keep)


def stochastic_depth_mask(
    batch: int,
    n_layers: int,
    layer_drop: float,
    generator: torch.Generator | None = None,
    schedule: str = "linear",
) -> torch.Tensor:
    """Stochastic depth (Huang et al. 2016, the linear decay rule): bool ``[batch, n_layers]``,
    True for the blocks a sample runs; block ``l`` is skipped with probability
    ``layer_drop * l / (n_layers - 1)`` (never the first, ``layer_drop`` at the last);
    ``schedule="uniform"`` skips every block with probability ``layer_drop``, which trains
    every pair of blocks to be skippable, as a router choosing any blocks needs. A
    skipped block is bypassed through its residual stream, the path the router's layer
    skipping takes at inference (:func:`~ac2vla_rl.models.layer_skip.run_gated_blocks`).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.vla import stochastic_depth_mask
        >>> m = stochastic_depth_mask(4000, 3, 0.4, torch.Generator().manual_seed(0))
        >>> [round(1 - float(x), 1) for x in m.float().mean(0)]  # skip rate per block
        [0.0, 0.2, 0.4]
        >>> m = stochastic_depth_mask(4000, 3, 0.4, torch.Generator().manual_seed(0), "uniform")
        >>> [round(1 - float(x), 1) for x in m.float().mean(0)]
        [0.4, 0.4, 0.4]
    """
    check_layer_drop(layer_drop)
    if schedule not in LAYER_DROP_SCHEDULES:
        raise ValueError(
            f"layer drop schedule must be one of {', '.join(LAYER_DROP_SCHEDULES)}, got "
            f"{schedule!r}"
        )
    if schedule == "uniform":
        depth = torch.ones(n_layers)
    else:
        depth = torch.arange(n_layers, dtype=torch.float32) / max(n_layers - 1, 1)
    return torch.rand(batch, n_layers, generator=generator) >= layer_drop * depth


def registered_instructions(num_tasks: int) -> list[str]:
    """The instructions of task ids ``0 .. num_tasks - 1`` from :data:`ac2vla_rl.envs.TASKS`."""
    from ac2vla_rl.envs.tasks import TASKS

    by_id = {spec.task_id: spec.instruction for spec in TASKS.values()}
    missing = [i for i in range(num_tasks) if i not in by_id]
    if missing:
        raise ValueError(f"no registered task with id {missing}; pass instructions= explicitly")
    return [by_id[i] for i in range(num_tasks)]


class DenseVLA(nn.Module):
    """The dense VLA policy network (no routing: every token, every layer, every step).

    Args:
        config: model configuration (:class:`VLAConfig` defaults when None).
        instructions: one instruction per task id; the registered tasks' when None.

    Keyword Args:
        embed_text: run the frozen text encoder now; ``False`` leaves a zero instruction table
            to be filled by ``load_state_dict`` (loading a checkpoint needs no text model).
        backbone: the transformer, any
            :class:`~ac2vla_rl.models.routable.RoutableBackbone` of width ``config.d_model``
            and depth ``config.n_layers`` (our :class:`~ac2vla_rl.models.backbone.Backbone` when
            None; :class:`~ac2vla_rl.models.hf_llama.LlamaBackbone` wraps a Hugging Face Llama).

    It implements :class:`~ac2vla_rl.models.routable.RoutableVLA`, the interface routing uses.

    Buffers ``proprio_mean``/``proprio_std`` normalise ``proprio`` (set them from the training
    data with :meth:`set_proprio_stats`; they are saved with the weights).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import DenseVLA, VLAConfig
        >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
        >>> vla = DenseVLA(cfg)
        >>> batch = {"pixels": torch.zeros(4, 3, 84, 84, dtype=torch.uint8),
        ...          "proprio": torch.zeros(4, 9), "task_id": torch.zeros(4, 1, dtype=torch.long),
        ...          "action_chunk": torch.zeros(4, 16, 7)}
        >>> vla.loss(batch).dim()
        0
    """

    def __init__(
        self,
        config: VLAConfig | None = None,
        instructions: Sequence[str] | None = None,
        *,
        embed_text: bool = True,
        backbone: RoutableBackbone | None = None,
    ):
        super().__init__()
        config = VLAConfig() if config is None else config
        self.config = config
        if embed_text and instructions is None:
            instructions = registered_instructions(config.num_tasks)
        d = config.d_model
        self.vision = VisionEncoder(config)
        self.text = TextEmbedder(config, instructions if embed_text else None)
        self.proprio_proj = nn.Linear(config.proprio_dim, d)
        self.cognition = nn.Parameter(torch.randn(d) * 0.02)
        if backbone is not None and backbone.n_layers != config.n_layers:
            raise ValueError(
                f"the backbone has {backbone.n_layers} blocks; config.n_layers is {config.n_layers}"
            )
        self.backbone = Backbone(config) if backbone is None else backbone
        self.head = DiffusionActionHead(config)
        self.register_buffer("proprio_mean", torch.zeros(config.proprio_dim))
        self.register_buffer("proprio_std", torch.ones(config.proprio_dim))
        self._compiled: CompiledVLA | None = None

    # -- compiled inference -------------------------------------------------------------
    def compile_inference(
        self,
        mode: str | None = None,
        buckets: Sequence[int] | None = None,
        backend: str | None = None,
    ) -> CompiledVLA:
        """Run inference (gradients off) through compiled graphs from now on: the vision
        encoder, the backbone blocks (one shared graph) and the DDIM loop
        (:class:`~ac2vla_rl.models.compiled.CompiledVLA`; ``mode``, ``buckets`` and
        ``backend`` go to it). Returns it; calling again replaces it. Training (gradients on)
        stays eager."""
        kwargs = {} if buckets is None else {"buckets": buckets}
        self._compiled = CompiledVLA(self, mode=mode, backend=backend, **kwargs)
        return self._compiled

    def __getstate__(self) -> dict[str, Any]:
        # compiled graphs do not pickle: a copy (a spawned worker's policy) compiles anew
        state = dict(self.__dict__)
        c = state.pop("_compiled", None)
        state["_compiled"] = None
        state["_compile_args"] = None if c is None else (c.mode, c.buckets, c.backend)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        args = state.pop("_compile_args", None)
        super().__setstate__(state)
        if args is not None:
            mode, buckets, backend = args
            mode = None if mode == "default" else mode
            self.compile_inference(mode=mode, buckets=buckets, backend=backend)

    @property
    def compiled(self) -> CompiledVLA | None:
        """The compiled stages (:meth:`compile_inference`), None when eager."""
        return self._compiled

    def _fast(self) -> CompiledVLA | None:
        """The compiled stages when they apply to this call (compiled, gradients off)."""
        if self._compiled is None or torch.is_grad_enabled():
            return None
        return self._compiled

    def active_compiled(self) -> CompiledVLA | None:
        """The compiled stages when they apply to this call (compiled, gradients off), None
        otherwise: the routed step runs its own compiled graphs through them."""
        return self._fast()

    def check_task_ids(self, task_id: torch.Tensor) -> None:
        """Raise ``ValueError`` for task ids outside the instruction table."""
        self.text.check_ids(task_id)

    def instruction_lengths(self, task_id: torch.Tensor) -> torch.Tensor:
        """The unpadded instruction tokens of each sample's task ``[B]``."""
        return self.text.mask[task_id.reshape(-1)].sum(-1)

    def inference_blocks(self) -> Sequence[Callable[..., torch.Tensor]]:
        """The backbone's blocks as callables ``block(h, angles, mask)``: the compiled ones
        when :meth:`compile_inference` applies to this call, the modules otherwise."""
        fast = self._fast()
        return self.backbone.blocks if fast is None else fast.blocks

    # -- stages -------------------------------------------------------------------------
    @torch.no_grad()
    def set_proprio_stats(self, mean: torch.Tensor, std: torch.Tensor, eps: float = 1e-2) -> None:
        """Set the ``proprio`` normalisation (``std`` floored at ``eps``)."""
        self.proprio_mean.copy_(mean.reshape(-1))
        self.proprio_std.copy_(std.reshape(-1).clamp_min(eps))

    def encode_vision(self, pixels: torch.Tensor, *, traced: bool = False) -> torch.Tensor:
        """``pixels`` uint8 ``[B, 3, H, W]`` -> vision tokens ``V`` ``[B, N_v, d]`` (``traced``:
        the patch embedding as one matrix product, the form compiled graphs trace)."""
        if traced:
            return self.vision.forward_matmul(pixels)
        fast = self._fast()
        return self.vision(pixels) if fast is None else fast.vision(pixels)

    def embed_text(
        self, task_id: torch.Tensor, *, checked: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``task_id`` ``[B, 1]`` (or ``[B]``) -> ``(E [B, T_max, d], mask [B, T_max] bool)``
        (``checked=False``: the ids were validated already, no host synchronisation)."""
        return self.text(task_id) if checked else self.text.lookup(task_id)

    def vision_center(self) -> torch.Tensor:
        """The constant part of the pooled vision feature ``v_bar`` ``[d]``: the mean of the
        position embeddings plus the patch bias (with token mixing, which is nonlinear: the
        pooled tokens of an all-zero input after scaling, a mid-grey image)."""
        if len(self.vision.mixer):  # nonlinear: the pooled tokens of a mid-grey image
            grey = torch.full((1, 3, self.config.image_size, self.config.image_size), 127.5)
            return self.vision(grey.to(self.vision.patch.weight)).mean((0, 1))
        return self.vision.position_embeddings().mean(0) + self.vision.patch.bias

    def readout_token(self, batch: int) -> torch.Tensor:
        """The learned cognition token ``[batch, 1, d]`` (the sequence's last token)."""
        return self.cognition.expand(batch, 1, self.config.d_model)

    def backbone_flops(self, n_tokens: torch.Tensor, layers_run: Any) -> torch.Tensor:
        """The compacted, layer-gated backbone's FLOPs per sample (float64 ``[B]``):
        ``layers_run`` blocks (``[B]`` or an int) on ``n_tokens`` ``[B]`` tokens each, from the
        backbone's cost model."""
        return self.backbone.block_flops(n_tokens) * layers_run

    def embed_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        """``proprio`` ``[B, P]`` -> the proprio token ``[B, 1, d]`` (normalised, projected)."""
        x = (proprio.to(self.proprio_mean.dtype) - self.proprio_mean) / self.proprio_std
        return self.proprio_proj(x)[:, None]

    def assemble(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        mask: torch.Tensor | None,
        proprio: torch.Tensor,
        positions: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The backbone input ``(tokens [B, S, d], positions, key_padding_mask or None)``.

        ``positions`` default to :func:`~ac2vla_rl.models.rope.default_positions` for ``V``'s
        token count. Text slots padded in *every* sample are dropped (their positions with
        them; RoPE positions are explicit, so the result is the same as masking them), and the
        key-padding mask is ``None`` when nothing else is padded.
        """
        b, n_v, d = V.shape
        n_t = E.shape[1]
        if positions is None:
            positions = default_positions(n_v, n_t, device=V.device)
        tokens = torch.cat((V, E, self.embed_proprio(proprio), self.readout_token(b)), dim=1)
        if mask is None or bool(mask.all()):
            return tokens, positions, None
        used = mask.any(0)
        if not bool(used.all()):
            dev = V.device
            idx = torch.cat(
                (
                    torch.arange(n_v, device=dev),
                    n_v + used.nonzero().reshape(-1),
                    torch.arange(n_v + n_t, n_v + n_t + 2, device=dev),
                )
            )
            tokens, positions, mask = tokens[:, idx], positions[..., idx], mask[:, used]
        if bool(mask.all()):
            return tokens, positions, None
        ones = mask.new_ones(b, n_v)
        kpm = torch.cat((ones, mask, mask.new_ones(b, 2)), dim=1)
        return tokens, positions, kpm

    def backbone_forward(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        mask: torch.Tensor | None,
        proprio: torch.Tensor,
        positions: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Run the backbone on ``[V, E, proprio, cognition]``; returns ``z_t`` ``[B, d]``."""
        tokens, positions, kpm = self.assemble(V, E, mask, proprio, positions)
        return run_backbone(self.backbone, tokens, positions, kpm, blocks=self.inference_blocks()).z

    def compacted_z(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        mask: torch.Tensor | None,
        proprio: torch.Tensor,
        token_mask: torch.Tensor,
        layer_mask: torch.Tensor | None = None,
        *,
        cells: bool = False,
        blocks: Sequence[Callable[..., torch.Tensor]] | None = None,
        timer: Any = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The backbone on the kept vision tokens only (Algorithm 1 lines 13-16): ``Compact``
        (``token_mask`` bool ``[B, N_v]``), ``RoPEAlign``, with ``cells`` the proportional
        attention bias (:func:`~ac2vla_rl.models.compaction.cell_key_bias`), the layers of
        ``layer_mask`` ``[B, L]`` (all when None) and the final norm. The pruned tokens are not
        computed. Returns ``z`` ``[B, d]`` and the tokens in each sample's sequence ``[B]``.
        The routed policy's missed steps and the teacher's token-drop training
        (:meth:`loss`'s ``token_drop``) both run it, so they see the same sequences.

        Examples:
            >>> import torch
            >>> from ac2vla_rl.models import DenseVLA, VLAConfig
            >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
            >>> vla = DenseVLA(cfg)
            >>> V = torch.randn(1, cfg.n_vision, 32); E, m = vla.embed_text(torch.tensor([[0]]))
            >>> keep = torch.zeros(1, cfg.n_vision, dtype=torch.bool); keep[0, :40] = True
            >>> z, n = vla.compacted_z(V, E, m, torch.zeros(1, 9), keep, cells=True)
            >>> z.shape, n.tolist()[0] < cfg.n_vision
            (torch.Size([1, 32]), True)
        """
        packed = compact(V, token_mask)
        positions = rope_align(packed.index, packed.n_orig, E.shape[1])
        tokens, positions, kpm = self.assemble(packed.tokens, E, mask, proprio, positions)
        if packed.valid is not None:
            pad = torch.ones_like(tokens[..., 0], dtype=torch.bool)
            pad[:, : packed.valid.shape[1]] = packed.valid
            kpm = pad if kpm is None else kpm & pad
        attn_mask = None
        if cells:
            # proportional attention: a kept patch's key counts for its cell of dropped patches
            bias = torch.zeros(tokens.shape[:2], device=V.device, dtype=tokens.dtype)
            kept = cell_sizes(token_mask).gather(1, packed.index).to(bias.dtype)
            bias[:, : kept.shape[1]] = cell_key_bias(kept)
            attn_mask = bias if kpm is None else bias.masked_fill(~kpm, float("-inf"))
        return self.gated_z(
            tokens, positions, kpm, layer_mask, attn_mask, blocks=blocks, timer=timer
        )

    def gated_z(
        self,
        tokens: torch.Tensor,
        positions: torch.Tensor,
        kpm: torch.Tensor | None,
        layer_mask: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        *,
        blocks: Sequence[Callable[..., torch.Tensor]] | None = None,
        timer: Any = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The layer-gated backbone on an assembled sequence (:meth:`assemble`'s ``tokens``,
        ``positions`` and key-padding mask ``kpm``; ``attn_mask`` replaces ``kpm`` in the
        attention when given, e.g. with a bias) and the final norm: ``z`` ``[B, d]`` and the
        tokens in each sample's sequence ``[B]``."""
        run = run_backbone(
            self.backbone,
            tokens,
            positions,
            kpm,
            layers=layer_mask,
            attn_mask=attn_mask,
            blocks=blocks,
            timer=timer,
        )
        return run.z, run.n_tokens

    def forward_z(
        self, pixels: torch.Tensor, proprio: torch.Tensor, task_id: torch.Tensor
    ) -> torch.Tensor:
        """Observation -> cognition feature ``z_t`` ``[B, d]``."""
        E, mask = self.embed_text(task_id)
        return self.backbone_forward(self.encode_vision(pixels), E, mask, proprio)

    def sample_actions(
        self,
        z: torch.Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
    ) -> torch.Tensor:
        """DDIM-sample action chunks ``[B, H+1, A]`` from ``z`` (``steps`` default 8)."""
        fast = self._fast()
        if fast is None:
            return self.head.sample(z, generator=generator, steps=steps)
        cfg = self.config
        gen_device = generator.device if generator is not None else z.device
        shape = (z.shape[0], cfg.chunk_len, cfg.action_dim)
        noise = torch.randn(shape, generator=generator, device=gen_device).to(z)
        return fast.ddim(z, noise, steps or cfg.ddim_steps)

    def forward(
        self,
        pixels: torch.Tensor,
        proprio: torch.Tensor,
        task_id: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Observation -> sampled action chunk ``[B, H+1, A]``."""
        return self.sample_actions(self.forward_z(pixels, proprio, task_id), generator)

    def loss(
        self,
        batch: Mapping[str, Any],
        generator: torch.Generator | None = None,
        repeats: int | None = None,
        *,
        token_drop: float = 0.0,
        token_keep: tuple[float, float] = (0.3, 0.9),
        cells: bool = True,
        token_keep_draw: str = "step",
        layer_drop: float = 0.0,
        layer_drop_schedule: str = "linear",
        token_masks: str = "random",
        dense_share: float = 0.0,
        dense_rows: int = 0,
        feature_match: float = 0.0,
    ) -> torch.Tensor:
        """Diffusion ``eps``-MSE on ``batch["action_chunk"]`` ``[B, H+1, A]``.

        ``batch`` holds ``pixels`` ``[B, 3, H, W]`` uint8, ``proprio`` ``[B, P]``, ``task_id``
        ``[B, 1]`` and ``action_chunk`` (a TensorDict or a dict). Each backbone pass trains the
        head on ``repeats`` noise draws (``config.head_repeats`` when None); ``generator`` draws
        the timesteps and noise.

        Token-drop training (an addition to the paper, off by default): the first
        ``round(token_drop * B)`` samples see only a random subset of their vision tokens
        (:func:`random_token_mask`, a kept share drawn uniformly from ``token_keep`` once per
        call), run as the routed policy runs a pruned step (:meth:`compacted_z`, with the
        proportional attention bias when ``cells``). A teacher trained so tolerates the
        router's compaction; with ``token_drop=0`` nothing is drawn and the loss is the plain one.
        ``token_keep_draw="sample"`` draws the kept share per sample instead of once per call.
        ``token_masks`` picks the subsets: ``"random"`` (uniform), ``"content"``
        (:func:`content_token_mask`, clumped by appearance as a router's are) or ``"mixed"``
        (each sample one of the two, with probability 1/2).

        Stochastic depth (``layer_drop`` > 0, an addition to the paper, off by default): every
        sample skips block ``l`` with probability ``layer_drop * l / (L - 1)``
        (:func:`stochastic_depth_mask`; ``layer_drop_schedule="uniform"``: ``layer_drop``
        at every block), bypassed through the residual stream as the router's
        layer skipping is at inference (the same :meth:`gated_z` / :meth:`compacted_z` path).
        With both off nothing is drawn and the loss is the plain one, bit for bit.

        ``dense_share`` (off at 0): the last ``round(dense_share * B)`` samples see neither
        regulariser (every token, every block), so that a fixed share of each batch keeps
        training the dense network the teacher is judged by; the regularised samples' draws
        are the same as without it. ``token_drop + dense_share`` must not exceed 1.

        ``dense_rows`` (off at 0): the last ``dense_rows`` samples see neither regulariser
        either, whatever ``dense_share`` (behaviour cloning puts the expert's recovery frames
        there with ``BCOptions.regularise_recovery=False``); the token-dropout share is cut
        to the samples before them.

        ``feature_match`` (off at 0): with a regulariser on, adds ``feature_match`` times
        :func:`feature_match_loss` against one more dense pass without gradient (none is run
        without a regulariser), so that a pruned pass learns to give the dense feature.
        """
        _check_loss_options(token_drop, token_keep, token_keep_draw, layer_drop, feature_match)
        b = batch["pixels"].shape[0]
        n_drop, n_dense = regularised_rows(b, token_drop, dense_share, dense_rows)
        layer_mask = self._layer_mask(batch, layer_drop, layer_drop_schedule, n_dense, generator)
        if not n_drop and layer_mask is None:
            z = self.forward_z(batch["pixels"], batch["proprio"], batch["task_id"])
        else:
            if token_masks not in TOKEN_MASK_KINDS:
                raise ValueError(
                    f"token_masks must be one of {', '.join(TOKEN_MASK_KINDS)}, got {token_masks!r}"
                )
            draw = (token_keep, token_keep_draw, cells, token_masks)
            z = self._regularised_z(batch, n_drop, draw, layer_mask, generator)
        target = batch["action_chunk"].to(z.dtype)
        reps = self.config.head_repeats if repeats is None else repeats
        loss = self.head.loss(z, target, generator=generator, repeats=reps)
        if feature_match > 0 and (n_drop or layer_mask is not None):
            loss = loss + feature_match * self._feature_match_term(batch, z)
        return loss

    def _layer_mask(
        self,
        batch: Mapping[str, Any],
        layer_drop: float,
        schedule: str,
        n_dense: int,
        generator: torch.Generator | None,
    ) -> torch.Tensor | None:
        """:meth:`loss`'s stochastic-depth keep mask ``[B, L]`` (None when ``layer_drop`` is
        0); the last ``n_dense`` samples run every block (their draws made all the same)."""
        if layer_drop <= 0:
            return None
        b = batch["pixels"].shape[0]
        mask = stochastic_depth_mask(b, self.config.n_layers, layer_drop, generator, schedule)
        mask = mask.to(batch["pixels"].device)
        if n_dense:
            mask[b - n_dense :] = True
        return mask

    def _feature_match_term(self, batch: Mapping[str, Any], z: torch.Tensor) -> torch.Tensor:
        """:func:`feature_match_loss` of the regularised features ``z`` against one dense pass
        of the same samples, run without gradient."""
        with torch.no_grad():
            z_dense = self.forward_z(batch["pixels"], batch["proprio"], batch["task_id"])
        return feature_match_loss(z, z_dense)

    def _regularised_z(
        self,
        batch: Mapping[str, Any],
        n_drop: int,
        draw: tuple[tuple[float, float], str, bool, str],
        layer_mask: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        """:meth:`loss`'s ``z`` under its regularisers: the first ``n_drop`` samples on a
        random share of their vision tokens (``draw`` = ``(token_keep, token_keep_draw,
        cells, token_masks)``, :meth:`compacted_z`), every sample under its stochastic-depth
        ``layer_mask`` (:meth:`gated_z`; None: every layer)."""
        token_keep, token_keep_draw, cells, kinds = draw
        b = batch["pixels"].shape[0]
        V = self.encode_vision(batch["pixels"])
        E, mask = self.embed_text(batch["task_id"])
        proprio = batch["proprio"]
        parts = []
        if n_drop:
            keep = self._token_keep(n_drop, token_keep, token_keep_draw, generator)
            token_mask = self._token_mask(V[:n_drop], keep, kinds, generator)
            sub = mask[:n_drop] if mask is not None else None
            z_drop, _ = self.compacted_z(
                V[:n_drop],
                E[:n_drop],
                sub,
                proprio[:n_drop],
                token_mask,
                None if layer_mask is None else layer_mask[:n_drop],
                cells=cells,
            )
            parts.append(z_drop)
        if n_drop < b:
            rest = mask[n_drop:] if mask is not None else None
            if layer_mask is None:
                parts.append(self.backbone_forward(V[n_drop:], E[n_drop:], rest, proprio[n_drop:]))
            else:
                tokens, positions, kpm = self.assemble(
                    V[n_drop:], E[n_drop:], rest, proprio[n_drop:]
                )
                z_rest, _ = self.gated_z(tokens, positions, kpm, layer_mask[n_drop:])
                parts.append(z_rest)
        z = torch.cat(parts)
        return z

    @staticmethod
    def _token_mask(
        V: torch.Tensor, keep: float | torch.Tensor, kinds: str, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The keep masks of token-drop training's samples ``V`` ``[n, N, d]`` (``kinds``: as
        :meth:`loss`'s ``token_masks``)."""
        n, n_tokens = V.shape[:2]
        if kinds == "random":
            return random_token_mask(n, n_tokens, keep, generator).to(V.device)
        content = content_token_mask(V, keep, generator)
        if kinds == "content":
            return content
        uniform = random_token_mask(n, n_tokens, keep, generator).to(V.device)
        pick = (torch.rand(n, generator=generator) < 0.5).to(V.device)
        return torch.where(pick[:, None], content, uniform)

    @staticmethod
    def _token_keep(
        n: int, token_keep: Sequence[float], draw: str, generator: torch.Generator | None
    ) -> float | torch.Tensor:
        """The kept share of token-drop training: one drawn for the call (``"step"``), or one
        per sample ``[n]`` (``"sample"``), uniform in ``token_keep``."""
        lo, hi = token_keep
        if draw == "step":
            return lo + (hi - lo) * float(torch.rand((), generator=generator))
        return lo + (hi - lo) * torch.rand(n, generator=generator)
