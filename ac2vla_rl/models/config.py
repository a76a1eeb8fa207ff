"""The dense VLA's configuration: one documented dataclass, stored as a plain dict in checkpoints.

Default configuration: the shipped teacher
------------------------------------------
``VLAConfig()`` is the configuration of ``ac2vla_rl/checkpoints/dense_teacher.pt`` (model card:
``checkpoints/README.md``) in every field but ``text_encoder``: the teacher's instruction table
was built with ``"minilm"``; the default stays ``"hashed"`` so that ``DenseVLA(VLAConfig())``
builds without the optional ``[text]`` extra (a checkpoint carries its instruction table, so
loading one runs no text encoder).

Sequence: 100 vision tokens (84 px, patch 8, 10 x 10; the 4-pixel remainder is cropped), up to
``max_text_tokens`` = 12 instruction tokens (MiniLM's ``[CLS] ... [SEP]`` of the longest
registered instruction; shorter ones are padded, and slots padded in the whole batch are
dropped), one proprio token and one cognition token: S <= 114.

Analytic FLOPs per sample and dense step (2 FLOPs per multiply-add;
:func:`~ac2vla_rl.models.dense_step_flops`), d = 192, L = 6 (6 heads of 32), MLP 4d, S = 114:
    linear layers  24 d^2 S   = 24 * 36,864 * 114  = 100.9 MFLOP per layer
    attention      4 S^2 d    =  4 * 12,996 * 192  =  10.0 MFLOP per layer
    6 layers                                        ~ 665 MFLOP
Action head (DiT, width 128, 1 block, 16 action tokens): ~ 6.5 MFLOP per denoising pass,
8 DDIM passes plus conditioning ~ 54.5 MFLOP; vision patch embedding ~ 7.4 MFLOP; text and
proprio projections ~ 1.8 MFLOP. A dense step is ~ 729 MFLOP, the backbone ~ 91% of it
(docs/design.md asks >= 85%).

Training (behaviour cloning): a sample costs one backbone pass and ``head_repeats`` = 4 head
passes (the head is cheap, so each backbone pass trains it on 4 noise draws): analytically
~ 0.70 GFLOP forward and ~ 3 x that with the backward, ~ 2.1 GFLOP per sample and ~ 67 GFLOP
per step at batch 32 (``FlopCounterMode`` counts 0.69 and 2.09 GFLOP per sample over the four
tasks' instructions). Measured (the model card's training table, 2 CPU cores): ~ 72 samples/s
in float32 (~ 150 GFLOP/s; 8,000 steps in 64 min) and ~ 90 samples/s with bfloat16 autocast.

Inference at batch 1, 2 threads (measured, the model card's cost table: the shipped weights,
``benchmarks/dense_cost.py``): vision ~ 0.23 ms, backbone ~ 6.5 ms, head ~ 3.1 ms, whole policy
step ~ 10.2 ms; 3.18 M parameters. The backbone is 91% of the FLOPs but ~ 64% of the latency:
the head's 8 passes are bound by per-op overhead, not FLOPs (~ 31% of the step for 7.5% of its
FLOPs), and the router never shortens them (Amdahl), so the head stays one DiT block, which keeps
the achievable speed-up higher. The backbone is compute-bound, so pruning tokens and layers shows
in wall-clock time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

__all__ = ["LATER_FIELDS", "VLAConfig", "dataclass_from_dict"]

#: fields added to :class:`VLAConfig` after the shipped teacher; left out of
#: :meth:`VLAConfig.identity_dict` while the vision mixer is off
LATER_FIELDS: tuple[str, ...] = ("vision_mixer", "vision_mixer_kernel")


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
    #: depthwise-convolution token-mixing blocks after the patch embedding (0: none, the shipped
    #: teacher's). Each block adds a ``vision_mixer_kernel``-square depthwise convolution over
    #: the token grid and a d x d projection to the tokens (pre-norm, residual, the projection
    #: zero-initialised), so that a vision token also carries its neighbours' content, as a
    #: ViT tower's tokens do: a pruned token's content then survives in the kept ones.
    vision_mixer: int = 0
    #: the mixing convolution's kernel size (odd)
    vision_mixer_kernel: int = 5
    #: proprio vector size (eef position 3, eef quaternion 4, gripper qpos 2)
    proprio_dim: int = 9
    # -- instruction --------------------------------------------------------------------
    #: number of task ids the instruction table holds (``task_id`` in [0, num_tasks))
    num_tasks: int = 4
    #: token slots per instruction (longer instructions are truncated, shorter ones padded)
    max_text_tokens: int = 12
    #: size of the frozen text encoder's token embeddings (MiniLM: 384)
    text_dim: int = 384
    #: frozen text encoder used to build the instruction table: "hashed" or "minilm" (the
    #: shipped teacher's; "hashed" by default, which needs no optional package)
    text_encoder: str = "hashed"
    # -- backbone -----------------------------------------------------------------------
    #: model width d
    d_model: int = 192
    #: number of transformer blocks L
    n_layers: int = 6
    #: attention heads (``d_model // n_heads`` must be even, for RoPE)
    n_heads: int = 6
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
        if (
            self.vision_mixer < 0
            or self.vision_mixer_kernel < 1
            or self.vision_mixer_kernel % 2 == 0
        ):
            raise ValueError(
                f"vision_mixer must be >= 0 and vision_mixer_kernel odd and >= 1, got "
                f"{self.vision_mixer} and {self.vision_mixer_kernel}"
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
    def chunk_shape(self) -> tuple[int, int]:
        """An action chunk's shape ``(H + 1, A)``."""
        return (self.chunk_len, self.action_dim)

    @property
    def head_dim(self) -> int:
        """Backbone attention head size."""
        return self.d_model // self.n_heads

    def to_dict(self) -> dict[str, Any]:
        """The configuration as a plain dict (for ``torch.load(weights_only=True)``)."""
        return asdict(self)

    def identity_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` without the fields added after the shipped teacher while they hold
        the value that reproduces it (:data:`LATER_FIELDS`), so that a config's fingerprint
        (a router's binding to its teacher) does not change when a field is added."""
        data = self.to_dict()
        if data["vision_mixer"] == 0:
            for name in LATER_FIELDS:
                data.pop(name)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VLAConfig:
        """Build from :meth:`to_dict`'s output; unknown keys raise ``ValueError``."""
        return dataclass_from_dict(cls, data)
