"""The dense VLA's configuration: one documented dataclass, stored as a plain dict in checkpoints.

Default configuration and its arithmetic (2 CPU cores; ``benchmarks/dense_cost.py``)
-----------------------------------------------------------------------------------
Sequence: 100 vision tokens (84 px, patch 8, 10 x 10; the 4-pixel remainder is cropped), up to
``max_text_tokens`` = 12 instruction tokens (MiniLM's ``[CLS] ... [SEP]`` of the longest
registered instruction; shorter ones are padded, and slots padded in the whole batch are
dropped), one proprio token and one cognition token: S <= 114.

Backbone FLOPs per sample and step (2 FLOPs per multiply-add), d = 256, L = 8, MLP 4d, S = 114:
    linear layers  24 d^2 S   = 24 * 65,536 * 114  = 179.3 MFLOP per layer
    attention      4 S^2 d    =  4 * 12,996 * 256  =  13.3 MFLOP per layer
    8 layers                                        ~ 1.54 GFLOP
Action head (DiT, width 128, 1 block, 16 action tokens): ~ 6.5 MFLOP per denoising pass,
8 DDIM passes plus conditioning ~ 55 MFLOP; vision patch embedding ~ 10 MFLOP. The backbone is
~ 96% of a dense step's FLOPs (DESIGN.md asks >= 85%).

Training (behaviour cloning): ~ 3 x forward FLOPs x batch = 3 x ~ 1.6 GFLOP x 32 ~ 150 GFLOP
per step; measured ~ 0.9 s per step at batch 32 on 2 idle cores (~ 165 GFLOP/s), i.e.
~ 4,000 steps (~ 128k samples, ~ 4 passes over 300 demos of ~ 100 steps) per hour. The head is
cheap, so each backbone pass trains it on ``head_repeats`` = 4 noise draws.

Inference at batch 1, 2 threads (measured on a shared machine): backbone ~ 12.6 ms at 112
tokens, head ~ 2.2 ms, vision ~ 0.15 ms, whole policy step ~ 15.6 ms. The head is one DiT block,
not two: its 8 passes are bound by per-op overhead, not FLOPs (two blocks measured 3.4 ms,
~ 21% of the step), and the router never shortens them (Amdahl), so the smaller head keeps the
achievable speed-up higher. The backbone is compute-bound (~ 2-3 ms floor of per-op overhead),
so pruning tokens and layers shows in wall-clock time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

__all__ = ["VLAConfig", "dataclass_from_dict"]


def dataclass_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """``cls(**data)`` for a dataclass ``cls``; keys that are not its fields raise ``ValueError``
    naming them (configs and options read back from checkpoints)."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {', '.join(unknown)}")
    return cls(**data)


@dataclass
class VLAConfig:
    """Configuration of :class:`~ac2vla_rl.models.DenseVLA` (the defaults: module docstring).

    Examples:
        >>> from ac2vla_rl.models import VLAConfig
        >>> cfg = VLAConfig()
        >>> cfg.n_vision, cfg.seq_len
        (100, 114)
        >>> VLAConfig.from_dict(cfg.to_dict()) == cfg
        True
    """

    # -- observation --------------------------------------------------------------------
    #: image height and width in pixels (square ``pixels`` uint8 [3, H, W])
    image_size: int = 84
    #: patch size; ``image_size // patch_size`` patches per side, the remainder is cropped
    patch_size: int = 8
    #: proprio vector size (eef position 3, eef quaternion 4, gripper qpos 2)
    proprio_dim: int = 9
    # -- instruction --------------------------------------------------------------------
    #: number of task ids the instruction table holds (``task_id`` in [0, num_tasks))
    num_tasks: int = 4
    #: token slots per instruction (longer instructions are truncated, shorter ones padded)
    max_text_tokens: int = 12
    #: size of the frozen text encoder's token embeddings (MiniLM: 384)
    text_dim: int = 384
    #: frozen text encoder used to build the instruction table: "hashed" or "minilm"
    text_encoder: str = "hashed"
    # -- backbone -----------------------------------------------------------------------
    #: model width d
    d_model: int = 256
    #: number of transformer blocks L
    n_layers: int = 8
    #: attention heads (``d_model // n_heads`` must be even, for RoPE)
    n_heads: int = 8
    #: MLP hidden size as a multiple of ``d_model``
    mlp_ratio: int = 4
    #: RoPE frequency base
    rope_base: float = 10000.0
    #: dropout in attention output and MLP (0 disables it)
    dropout: float = 0.0
    # -- action head --------------------------------------------------------------------
    #: action size (OSC_POSE deltas 6 + gripper 1)
    action_dim: int = 7
    #: actions per chunk, H + 1
    chunk_len: int = 16
    #: DiT width
    head_width: int = 128
    #: DiT blocks
    head_layers: int = 1
    #: DiT attention heads
    head_heads: int = 4
    #: DDPM training steps
    diffusion_steps: int = 100
    #: noise schedule: "squaredcos" (Nichol & Dhariwal's cosine) or "linear"
    noise_schedule: str = "squaredcos"
    #: DDIM sampling steps at inference
    ddim_steps: int = 8
    #: clip the predicted clean actions to [-1, 1] during DDIM sampling
    clip_sample: bool = True
    #: noise draws per backbone pass in training (the head is cheap; see module docstring)
    head_repeats: int = 4

    def __post_init__(self) -> None:
        if self.image_size < self.patch_size:
            raise ValueError(f"image_size {self.image_size} < patch_size {self.patch_size}")
        if self.d_model % self.n_heads or (self.d_model // self.n_heads) % 2:
            raise ValueError(
                f"d_model {self.d_model} must split into {self.n_heads} heads of even size"
            )
        if self.head_width % self.head_heads or (self.head_width // self.head_heads) % 2:
            raise ValueError(
                f"head_width {self.head_width} must split into {self.head_heads} heads"
            )
        if self.text_encoder not in ("hashed", "minilm"):
            raise ValueError(
                f"text_encoder must be 'hashed' or 'minilm', got {self.text_encoder!r}"
            )
        if self.noise_schedule not in ("squaredcos", "linear"):
            raise ValueError(f"unknown noise_schedule {self.noise_schedule!r}")
        if not 1 <= self.ddim_steps <= self.diffusion_steps:
            raise ValueError(f"ddim_steps must be in [1, {self.diffusion_steps}]")

    @property
    def grid(self) -> int:
        """Patches per side."""
        return self.image_size // self.patch_size

    @property
    def n_vision(self) -> int:
        """Vision tokens N_v."""
        return self.grid * self.grid

    @property
    def seq_len(self) -> int:
        """Dense sequence length: vision + text slots + proprio + cognition."""
        return self.n_vision + self.max_text_tokens + 2

    @property
    def head_dim(self) -> int:
        """Backbone attention head size."""
        return self.d_model // self.n_heads

    def to_dict(self) -> dict[str, Any]:
        """The configuration as a plain dict (for ``torch.load(weights_only=True)``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VLAConfig:
        """Build from :meth:`to_dict`'s output; unknown keys raise ``ValueError``."""
        return dataclass_from_dict(cls, data)
