"""Behaviour cloning of the dense VLA (diffusion loss) on a demo buffer, resumable exactly.

:class:`BCDataset` turns demonstrations (a TorchRL ``ReplayBuffer`` such as
``ac2vla_rl.demos.load_demos(path)`` returns, or a flat ``TensorDict`` of transitions ordered by
episode) into training samples ``pixels`` ``[3, H, W]`` uint8, ``proprio`` ``[P]``, ``task_id``
``[1]`` and ``action_chunk`` ``[H+1, A]``: the actions ``t .. t+H`` of the same episode, the last
action repeated past the episode's end. :func:`train_bc` trains on it.

Determinism: batch ``s`` (indices, pixel shifts, diffusion timesteps and noise) is drawn from a
``torch.Generator`` seeded from ``(seed, s)`` alone, and checkpoints hold the weights, the
optimizer, the step and every RNG state, so training ``N`` steps in one go or in two runs with a
resume in between gives identical weights.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.bc import BCDataset
    >>> demos = TensorDict({"pixels": torch.zeros(5, 3, 84, 84, dtype=torch.uint8),
    ...     "proprio": torch.zeros(5, 9), "task_id": torch.zeros(5, 1, dtype=torch.long),
    ...     "action": torch.arange(5.)[:, None].expand(5, 7),
    ...     "episode": torch.tensor([0, 0, 0, 1, 1])}, [5])
    >>> data = BCDataset.from_source(demos, chunk_len=4)
    >>> data.get(torch.tensor([1]))["action_chunk"][0, :, 0].tolist()
    [1.0, 2.0, 2.0, 2.0]
"""

from __future__ import annotations

import hashlib
import math
import random
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import MISSING, asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from ac2vla_rl.models.checkpoint import load_checkpoint, save_checkpoint
from ac2vla_rl.models.config import VLAConfig, dataclass_from_dict
from ac2vla_rl.models.vla import (
    LAYER_DROP_SCHEDULES,
    TOKEN_KEEP_DRAWS,
    TOKEN_MASK_KINDS,
    DenseVLA,
    check_dense_share,
    check_feature_match,
    check_layer_drop,
    check_token_drop,
)
from ac2vla_rl.policy.dense import load_dense_vla

__all__ = [
    "BCDataset",
    "BCOptions",
    "BCResult",
    "END_KEY",
    "MOVE_KEY",
    "PHASE_KEY",
    "EPISODE_KEYS",
    "check_amp",
    "check_ema_decay",
    "check_proprio_perturbation",
    "check_recovery_weight",
    "chunk_indices",
    "foreshadowing",
    "grow_vision_mixer",
    "options_from_dict",
    "perturb_proprio",
    "random_shift",
    "recovery_age",
    "recovery_window",
    "recoveries_last",
    "step_generator",
    "train_bc",
    "weight_average",
]

#: where the episode index is looked for, in order (a ``SliceSampler``'s ``traj_key`` first)
EPISODE_KEYS: tuple = ("episode", "episode_id", "episode_index", ("collector", "traj_ids"))
#: episode ends, used when no episode index is stored
END_KEY = ("next", "done")
#: the env's displacement flag (True on the step that moved the object; ``--perturb`` stores)
MOVE_KEY = ("next", "perturbed")
#: the scripted expert's phase per frame (:class:`~ac2vla_rl.envs.experts.Phase`)
PHASE_KEY = "expert_phase"


def chunk_indices(episode: torch.Tensor, chunk_len: int) -> torch.Tensor:
    """Indices ``[N, chunk_len]`` of the actions ``t .. t + chunk_len - 1`` of each frame's episode.

    ``episode`` ``[N]`` labels frames stored contiguously per episode (a new episode starts
    wherever the label changes); indices past an episode's last frame repeat that frame.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.bc import chunk_indices
        >>> chunk_indices(torch.tensor([7, 7, 7, 2, 2]), 3).tolist()
        [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
    """
    episode = episode.reshape(-1)
    n = episode.numel()
    starts = torch.ones(n, dtype=torch.bool)
    starts[1:] = episode[1:] != episode[:-1]
    segment = torch.cumsum(starts.long(), 0) - 1
    seg_end = torch.zeros(int(segment[-1]) + 1, dtype=torch.long)
    seg_end.scatter_reduce_(0, segment, torch.arange(n), reduce="amax", include_self=False)
    end = seg_end[segment]
    idx = torch.arange(n)[:, None] + torch.arange(chunk_len)[None]
    return torch.minimum(idx, end[:, None])


def random_shift(pixels: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """DrQ-style augmentation: replicate-pad by ``pad`` pixels, crop back at a random offset.

    One offset per image, drawn from ``generator``; ``pad = 0`` returns ``pixels`` unchanged.
    """
    if pad <= 0:
        return pixels
    b, _, h, w = pixels.shape
    padded = F.pad(pixels.float(), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).tolist()
    out = torch.stack([padded[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(offsets)])
    return out.round().to(pixels.dtype)


def perturb_proprio(
    proprio: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    *,
    drop: float = 0.0,
    noise: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Proprio augmentation, so that the image has to carry where the target is.

    Each sample's whole ``proprio`` ``[B, P]`` is replaced by ``mean`` (the model's normalised
    zero) with probability ``drop``; the others get Gaussian noise of ``noise`` times each
    feature's ``std`` (the model's normalisation statistics). ``drop = noise = 0`` returns
    ``proprio`` itself and draws nothing from ``generator``, so old recipes reproduce bit for bit.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.bc import perturb_proprio
        >>> p = torch.ones(4, 3)
        >>> perturb_proprio(p, torch.zeros(3), torch.ones(3)) is p
        True
        >>> perturb_proprio(p, torch.zeros(3), torch.ones(3), drop=1.0).abs().sum().item()
        0.0
    """
    check_proprio_perturbation(drop, noise)
    if drop == 0.0 and noise == 0.0:
        return proprio
    out = proprio.float()
    mean = mean.to(out).reshape(1, -1)
    std = std.to(out).reshape(1, -1)
    if noise > 0.0:
        eps = torch.randn(out.shape, generator=generator).to(out)
        out = out + noise * std * eps
    if drop > 0.0:
        dropped = (torch.rand(out.shape[0], generator=generator) < drop).to(out.device)
        out = torch.where(dropped[:, None], mean.expand_as(out), out)
    return out.to(proprio.dtype)


def check_proprio_perturbation(drop: float, noise: float) -> None:
    """Raise ``ValueError`` unless ``0 <= drop <= 1`` and ``noise >= 0`` (finite)."""
    if not (0.0 <= drop <= 1.0 and 0.0 <= noise < math.inf):
        raise ValueError(
            f"proprio_drop must be in [0, 1] and proprio_noise a finite value >= 0 (0 turns "
            f"each off), got proprio_drop={drop!r}, proprio_noise={noise!r}"
        )


def step_generator(seed: int, step: int) -> torch.Generator:
    """The generator of training step ``step``: seeded from SHA-256 of ``(seed, step)``."""
    digest = hashlib.sha256(f"ac2vla_rl.bc:{int(seed)}:{int(step)}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))


def recovery_age(phase: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """Steps since the expert last went back a phase in the frame's episode, ``-1`` where it never did.

    A *recovery* starts at a frame whose expert phase (:class:`~ac2vla_rl.envs.experts.Phase`)
    went back from the previous frame's: to an earlier phase (``DESCEND`` -> ``APPROACH`` when
    the object moved from under the gripper, ``GRASP`` -> ``DESCEND``, ``LOWER`` -> ``MOVE``),
    or to ``RETREAT`` from ``DESCEND`` or ``GRASP``. ``RETREAT`` -> ``APPROACH`` is the way on
    after a retreat, not a new recovery. Those frames are rare and are where the teacher has to
    act on the image; ``BCOptions.recovery_weight`` draws the first ``recovery_len`` frames of
    each more often. Not every recovery follows a disturbance: the noisy expert also drifts off
    its target and goes back (129 ``DESCEND`` -> ``APPROACH`` in the 500 standard Lift
    demonstrations of ``docs/research/teacher.md``).

    Args:
        phase: int ``[N]`` expert phases, frames of one episode contiguous and in order.
        episode: int ``[N]`` episode index per frame.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.bc import recovery_age
        >>> phase = torch.tensor([0, 1, 1, 0, 0, 1, 2, 0, 1])
        >>> episode = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1, 1])
        >>> recovery_age(phase, episode).tolist()
        [-1, -1, -1, 0, 1, 2, 3, -1, -1]
    """
    from ac2vla_rl.envs.experts import Phase

    phase, episode = phase.reshape(-1).long(), episode.reshape(-1).long()
    if phase.shape != episode.shape:
        raise ValueError(f"phase {tuple(phase.shape)} and episode {tuple(episode.shape)} differ")
    age = torch.full_like(phase, -1)
    if phase.numel() < 2:
        return age
    prev, cur = phase[:-1], phase[1:]
    same = episode[1:] == episode[:-1]
    back = (cur < prev) & (prev != int(Phase.RETREAT))
    gave_up = (cur == int(Phase.RETREAT)) & (
        (prev == int(Phase.DESCEND)) | (prev == int(Phase.GRASP))
    )
    start = torch.zeros_like(phase, dtype=torch.bool)
    start[1:] = same & (back | gave_up)
    new_episode = torch.ones_like(start)
    new_episode[1:] = ~same
    # the latest event at or before each frame, a recovery start (odd code) or an episode's
    # first frame (even code): a running max of 2 * index (+ 1 for a start)
    idx = torch.arange(phase.numel())
    code = torch.where(start, 2 * idx + 1, torch.where(new_episode, 2 * idx, -1))
    last = torch.cummax(code, 0).values
    return torch.where(last % 2 == 1, idx - last // 2, age)


def foreshadowing(perturbed: torch.Tensor, chunk_index: torch.Tensor) -> torch.Tensor:
    """Per frame: True where the frame's action chunk holds actions chosen after the object
    was displaced, a move the frame's own image cannot show.

    ``perturbed`` ``[N]`` is the env's ``("next", "perturbed")`` flag (True on the step ``k``
    whose physics ran with the object moved; :mod:`ac2vla_rl.envs.perturbation`), so frame
    ``k + 1`` is the first to show the move and its action the first to react.
    ``chunk_index`` is :func:`chunk_indices`' ``[N, H]``. The frames ``k - H + 2 .. k`` of the
    episode are flagged: their targets turn towards an object that their image shows where it
    was, which no policy can predict, and ``BCOptions.drop_foreshadowing`` leaves them out.

    Example:
        >>> import torch
        >>> from ac2vla_rl.bc import chunk_indices, foreshadowing
        >>> moved = torch.tensor([0, 0, 0, 1, 0, 0, 0, 0]).bool()  # step 3, one episode
        >>> foreshadowing(moved, chunk_indices(torch.zeros(8), 3)).int().tolist()
        [0, 0, 1, 1, 0, 0, 0, 0]
    """
    p = perturbed.reshape(-1).long()
    if chunk_index.shape[0] != p.shape[0]:
        raise ValueError(f"perturbed holds {p.shape[0]} frames, chunk_index {chunk_index.shape[0]}")
    # moves at steps t .. last - 1 (last: the chunk's final frame) are seen inside the chunk
    before = torch.cat([p.new_zeros(1), torch.cumsum(p, 0)])
    last = chunk_index[:, -1].long()
    t = torch.arange(p.shape[0])
    return (before[last] - before[t]) > 0


class BCDataset:
    """Frames and their action-chunk targets, indexed by ``get(indices)``.

    Holds the source tensordict (``pixels``, ``proprio``, ``task_id``, and ``action`` or
    ``action_chunk``; memory-mapped storage stays memory-mapped) and, when the chunks are not
    stored, the ``[N, H+1]`` action indices from :func:`chunk_indices`. ``recovery`` is each
    frame's :func:`recovery_age` when the frames carry the expert's phase (``-1``: none), else
    None. ``foreshadow`` is each frame's :func:`foreshadowing` flag when the frames carry the
    env's ``("next", "perturbed")`` (stores collected with ``--perturb``), else None.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.bc import BCDataset
        >>> td = TensorDict({"pixels": torch.zeros(3, 3, 84, 84, dtype=torch.uint8),
        ...     "proprio": torch.zeros(3, 9), "task_id": torch.zeros(3, 1, dtype=torch.long),
        ...     "action_chunk": torch.zeros(3, 16, 7)}, [3])
        >>> len(BCDataset(td))
        3
    """

    def __init__(
        self,
        frames: TensorDictBase,
        chunk_index: torch.Tensor | None = None,
        store: torch.Tensor | None = None,
        recovery: torch.Tensor | None = None,
        foreshadow: torch.Tensor | None = None,
    ):
        missing = [k for k in ("pixels", "proprio", "task_id") if k not in frames.keys()]
        if chunk_index is None and "action_chunk" not in frames.keys():
            missing.append("action_chunk (or action + an episode index)")
        if missing:
            raise KeyError(f"BC data is missing {', '.join(missing)}")
        self.frames = frames
        self.chunk_index = chunk_index
        #: which of the concatenated datasets each frame came from (:meth:`concat`), else None
        self.store = store
        if recovery is not None and recovery.shape != (frames.shape[0],):
            raise ValueError(
                f"recovery must hold one age per frame ({frames.shape[0]}), got "
                f"{tuple(recovery.shape)}"
            )
        #: steps since the frame's recovery started (:func:`recovery_age`), -1: none; or None
        self.recovery = recovery
        if foreshadow is not None and foreshadow.shape != (frames.shape[0],):
            raise ValueError(
                f"foreshadow must hold one flag per frame ({frames.shape[0]}), got "
                f"{tuple(foreshadow.shape)}"
            )
        #: the frame's chunk reacts to a move its image does not show (:func:`foreshadowing`)
        self.foreshadow = foreshadow

    @classmethod
    def from_source(
        cls,
        source: Any,
        chunk_len: int = 16,
        episode_key: Any = None,
    ) -> BCDataset:
        """From a ``ReplayBuffer`` (its stored frames) or a flat ``TensorDict``.

        Without ``action_chunk``, chunks come from ``action`` and the episode index
        ``episode_key`` (the buffer sampler's ``traj_key``, else the first of
        :data:`EPISODE_KEYS` present, else episodes split after each ``("next", "done")``).
        """
        frames = source
        sampler_key = None
        if hasattr(source, "storage") and not isinstance(source, TensorDictBase):
            sampler_key = getattr(getattr(source, "sampler", None), "traj_key", None)
            frames = source.storage[: len(source)]
        if not isinstance(frames, TensorDictBase):
            raise TypeError(f"BC data must be a ReplayBuffer or a TensorDict, got {type(source)}")
        frames = frames.reshape(-1)
        if "action_chunk" in frames.keys():
            return cls(frames)
        keys = [episode_key] if episode_key is not None else [sampler_key, *EPISODE_KEYS]
        keys = [k for k in keys if k is not None and k in frames.keys(include_nested=True)]
        if keys:
            episode = frames.get(keys[0]).reshape(-1)
        elif episode_key is None and END_KEY in frames.keys(include_nested=True):
            # no episode index: a new episode starts after every ("next", "done")
            done = frames.get(END_KEY).reshape(-1).long()
            episode = torch.cat((done.new_zeros(1), torch.cumsum(done[:-1], 0)))
        else:
            episode = None
        if episode is None or "action" not in frames.keys():
            raise KeyError(
                "BC data needs action_chunk, or action plus an episode index (one of "
                f"{EPISODE_KEYS}, episode_key=..., or {END_KEY}); found keys "
                f"{list(frames.keys(True))}"
            )
        recovery = None
        if PHASE_KEY in frames.keys():
            recovery = recovery_age(frames.get(PHASE_KEY), episode)
        index = chunk_indices(episode, chunk_len)
        foreshadow = None
        if MOVE_KEY in frames.keys(include_nested=True):
            foreshadow = foreshadowing(frames.get(MOVE_KEY), index)
        return cls(frames, index, recovery=recovery, foreshadow=foreshadow)

    @classmethod
    def concat(cls, datasets: Sequence[BCDataset]) -> BCDataset:
        """One dataset of several (e.g. a standard and a disturbed demonstration store).

        The frames are concatenated in memory (only the keys training reads), and each
        dataset's chunk indices are shifted by the frames before it, so a chunk never crosses
        from one dataset into the next. One dataset is returned as it is (still memory-mapped).

        Raises:
            ValueError: no dataset, or datasets that differ in chunk length or in how their
                chunks are held (stored ``action_chunk`` against indices into ``action``).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from ac2vla_rl.bc import BCDataset
            >>> def one(n):
            ...     return BCDataset(TensorDict({"pixels": torch.zeros(n, 3, 8, 8, dtype=torch.uint8),
            ...         "proprio": torch.zeros(n, 9), "task_id": torch.zeros(n, 1, dtype=torch.long),
            ...         "action_chunk": torch.zeros(n, 4, 7)}, [n]))
            >>> len(BCDataset.concat([one(3), one(2)]))
            5
        """
        datasets = list(datasets)
        if not datasets:
            raise ValueError("BCDataset.concat needs at least one dataset, got none")
        if len(datasets) == 1:
            return datasets[0]
        lengths = {d.chunk_len for d in datasets}
        indexed = {d.chunk_index is not None for d in datasets}
        if len(lengths) > 1 or len(indexed) > 1:
            raise ValueError(
                "BCDataset.concat needs datasets of one chunk length and one chunk layout; got "
                f"chunk lengths {sorted(lengths)} and "
                f"{'both stored chunks and action indices' if len(indexed) > 1 else 'one layout'}"
            )
        keys = ["pixels", "proprio", "task_id"]
        keys.append("action" if datasets[0].chunk_index is not None else "action_chunk")
        frames = torch.cat([d.frames.select(*keys).to_tensordict() for d in datasets], dim=0)
        store = torch.cat(
            [torch.full((len(d),), i, dtype=torch.long) for i, d in enumerate(datasets)]
        )
        recovery = None
        if any(d.recovery is not None for d in datasets):
            recovery = torch.cat(
                [
                    d.recovery
                    if d.recovery is not None
                    else torch.full((len(d),), -1, dtype=torch.long)
                    for d in datasets
                ]
            )
        foreshadow = None
        if any(d.foreshadow is not None for d in datasets):
            foreshadow = torch.cat(
                [
                    d.foreshadow
                    if d.foreshadow is not None
                    else torch.zeros(len(d), dtype=torch.bool)
                    for d in datasets
                ]
            )
        if datasets[0].chunk_index is None:
            return cls(frames, store=store, recovery=recovery, foreshadow=foreshadow)
        offsets = torch.cumsum(torch.tensor([0] + [len(d) for d in datasets[:-1]]), 0)
        index = torch.cat(
            [d.chunk_index + int(o) for d, o in zip(datasets, offsets, strict=True)], dim=0
        )
        return cls(frames, index, store, recovery, foreshadow)

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def chunk_len(self) -> int:
        """Actions per target chunk."""
        if self.chunk_index is not None:
            return self.chunk_index.shape[1]
        return self.frames.get("action_chunk").shape[1]

    def get(self, indices: torch.Tensor) -> TensorDict:
        """Samples ``pixels``, ``proprio``, ``task_id``, ``action_chunk`` at ``indices``."""
        f = self.frames
        out = {
            "pixels": f.get("pixels")[indices],
            "proprio": f.get("proprio")[indices].float(),
            "task_id": f.get("task_id")[indices].reshape(-1, 1).long(),
        }
        if self.chunk_index is None:
            out["action_chunk"] = f.get("action_chunk")[indices].float()
        else:
            out["action_chunk"] = f.get("action")[self.chunk_index[indices]].float()
        return TensorDict(out, batch_size=[len(indices)])

    def proprio_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and standard deviation of ``proprio`` over all frames."""
        p = self.frames.get("proprio")[:].float()
        return p.mean(0), p.std(0)


def _option(default: Any = MISSING, help: str = "", **kw: Any) -> Any:
    """A documented option: ``help`` is the field's doc and its command-line help."""
    return field(default=default, metadata={"help": help}, **kw)


@dataclass
class BCOptions:
    """Behaviour-cloning options; each field's ``metadata["help"]`` documents it (and
    ``train/pretrain.py`` turns each field into a command-line flag of that help)."""

    steps: int = _option(4000, "optimisation steps in total")
    batch_size: int = _option(32, "samples per step")
    lr: float = _option(3e-4, "peak learning rate (AdamW)")
    weight_decay: float = _option(0.05, "AdamW weight decay, on weight matrices only")
    warmup_steps: int = _option(200, "linear learning-rate warm-up steps")
    min_lr_ratio: float = _option(
        0.1, "final learning rate of the cosine decay, as a fraction of the peak lr"
    )
    grad_clip: float = _option(1.0, "gradient-norm clipping (0 disables it)")
    seed: int = _option(
        0, "seed of the batches, augmentation and diffusion noise (and the model initialisation)"
    )
    shift_pixels: int = _option(4, "random-shift augmentation in pixels (0 disables it)")
    checkpoint_path: str | None = _option(
        None, "resumable trainer checkpoint (also a policy checkpoint); none saves nothing"
    )
    checkpoint_every: int = _option(
        250, "trainer checkpoint every this many steps (and at the end)"
    )
    eval_every: int = _option(0, "closed-loop success check every this many steps (0 disables it)")
    eval_tasks: list[str] = _option(
        help="tasks of the success check", default_factory=lambda: ["Lift"]
    )
    eval_episodes: int = _option(5, "episodes per task of the success check")
    eval_max_steps: int | None = _option(
        None, "step limit of the success-check episodes (none: the task's horizon)"
    )
    log_every: int = _option(10, "record the loss every this many steps")
    progress: bool = _option(True, "show a tqdm progress bar")
    device: str = _option(
        "cpu", 'device to train on ("cpu", "cuda", ...); batches are drawn on the CPU, moved there'
    )
    amp: bool = _option(
        False,
        "bfloat16 autocast of the forward pass (the loss and the optimizer stay float32); on "
        "CPUs with AVX512-BF16 about 1.5-2x faster per step, on CPUs without it (no native "
        "bfloat16) many times slower",
    )
    init_from: str | None = _option(
        None,
        "warm start from this policy or trainer checkpoint: its config and weights, a fresh "
        "optimizer and schedule (ignored when resuming the trainer checkpoint)",
    )
    token_drop: float = _option(
        0.0,
        "share of each batch trained on a random subset of its vision tokens, run as the routed "
        "policy runs a pruned step (hard compaction, RoPE-aligned positions, proportional "
        "attention), so the teacher tolerates the router's compaction (0: off)",
    )
    token_keep: list[float] = _option(
        help="range (low high) of the kept share of vision tokens for --token-drop's samples, "
        "drawn uniformly (once per step or per sample: --token-keep-draw)",
        default_factory=lambda: [0.3, 0.9],
    )
    token_keep_draw: str = _option(
        "step",
        "how --token-keep's share is drawn: step (once per step for all its samples, the first "
        "recipe) or sample (per sample)",
    )
    token_masks: str = _option(
        "random",
        "which subsets --token-drop's samples keep: random (uniform, the first recipe), content "
        "(the top share by a random projection of the tokens, clumped by appearance as a "
        "router's choice is) or mixed (each sample one of the two)",
    )
    token_weighting: str = _option(
        "cells",
        "how --token-drop's kept tokens weigh in attention: cells (each counts for the dropped "
        "patches nearest to it, the proportional attention; routed policies run it with "
        "token_weighting='cells') or none (plain attention over the kept tokens, the routed "
        "policy's default)",
    )
    layer_drop: float = _option(
        0.0,
        "stochastic depth: each sample skips backbone block l with probability "
        "layer_drop * l / (L - 1) (the last block: layer_drop), through the residual-skip path "
        "the router's layer skipping uses, so the teacher tolerates skipped layers (0: off)",
    )
    layer_drop_schedule: str = _option(
        "linear",
        "how --layer-drop spreads over the blocks: linear (0 at the first block, layer_drop at "
        "the last, the first recipe) or uniform (layer_drop at every block, so that any blocks "
        "a router picks were skipped in training)",
    )
    dense_share: float = _option(
        0.0,
        "share of each batch (its last samples) that sees neither --token-drop nor --layer-drop, "
        "so the dense network keeps a fixed share of the gradient (0: off, the first recipes)",
    )
    feature_match: float = _option(
        0.0,
        "weight of the self-distillation term of --token-drop's and --layer-drop's samples: the "
        "squared distance of their cognition feature from the same samples' dense one "
        "(detached), relative to its norm (0: off, the first recipes)",
    )
    task_weights: list[float] | None = _option(
        None,
        "sampling weight of each task id's frames, indexed by task id, e.g. 2 1 1 1 draws task "
        "0's frames twice as often per frame (none: uniform over frames)",
    )
    store_weights: list[float] | None = _option(
        None,
        "sampling weight of each demonstration store's frames, in the order of pretrain.py's "
        "--demos (BCDataset.concat's), multiplied with --task-weights', e.g. 1 0.5 draws the "
        "second store's frames half as often per frame (none: uniform over frames)",
    )
    proprio_drop: float = _option(
        0.0,
        "share of samples whose whole proprio is replaced by its mean (the normalised zero), so "
        "that the image has to say where the target is (0: off)",
    )
    proprio_noise: float = _option(
        0.0,
        "Gaussian noise on the other samples' proprio, in units of each feature's standard "
        "deviation over the demonstrations (0: off)",
    )
    recovery_weight: float = _option(
        1.0,
        "sampling weight of the first --recovery-len frames of each recovery (the expert going "
        "back a phase, e.g. when the object moved from under the gripper; "
        "ac2vla_rl.bc.recovery_age), multiplied with the task and store weights (1: off)",
    )
    recovery_len: int = _option(
        12, "frames from a recovery's start that --recovery-weight applies to"
    )
    drop_foreshadowing: bool = _option(
        True,
        "leave out the frames whose action chunk reacts to an object displacement their image "
        "does not show yet (ac2vla_rl.bc.foreshadowing; only data that records the env's "
        "(next, perturbed) flag, as stores collected with --perturb do, has any)",
    )
    regularise_recovery: bool = _option(
        True,
        "train the first --recovery-len frames of each recovery under --token-drop and "
        "--layer-drop like every other frame; --no-regularise-recovery gives them every token "
        "and block (the batch's last rows, as --dense-share's), so that the regularisers do "
        "not compete with learning the recoveries (needs the expert's phase per frame)",
    )
    ema_decay: float = _option(
        0.0,
        "exponential moving average of the weights (torch.optim.swa_utils.AveragedModel), "
        "updated after every step with this decay, e.g. 0.999; the success check, the result "
        "and pretrain.py's --out are the average, the trainer checkpoint keeps both (0: off)",
    )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (stored in checkpoints)."""
        return asdict(self)


@dataclass
class BCResult:
    """What :func:`train_bc` returns."""

    model: DenseVLA
    step: int
    history: list[dict[str, float]]
    checkpoint_path: str | None = None


def _lr_at(opts: BCOptions, step: int) -> float:
    if step < opts.warmup_steps:
        return opts.lr * (step + 1) / opts.warmup_steps
    span = max(1, opts.steps - opts.warmup_steps)
    progress = min(1.0, (step - opts.warmup_steps) / span)
    ratio = opts.min_lr_ratio + (1 - opts.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return opts.lr * ratio


def _make_optimizer(model: DenseVLA, opts: BCOptions) -> torch.optim.Optimizer:
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() < 2]
    return torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": opts.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=opts.lr,
        betas=(0.9, 0.95),
    )


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": {
            "name": np_state[0],
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(
        (
            n["name"],
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )


def _save(path, model, opt, step, opts, history, ema=None) -> None:
    """Write the trainer checkpoint (a ``"bc_trainer"`` checkpoint, also a policy checkpoint of
    the trained, not the averaged, weights; the average rides in ``trainer["ema"]``)."""
    trainer = {"step": step, "optimizer": opt.state_dict(), "rng": _rng_state()}
    if ema is not None:
        trainer["ema"] = {
            "state_dict": ema.module.state_dict(),
            "n_averaged": int(ema.n_averaged),
        }
    save_checkpoint(
        path,
        "bc_trainer",
        config=model.config.to_dict(),
        state_dict=model.state_dict(),
        metadata={"trained_steps": step, "bc_options": opts.to_dict()},
        trainer={**trainer, "history": history},
    )


def _check_options(saved: dict[str, Any], opts: BCOptions, path: str) -> None:
    # options that change the trajectory must match for an exact resume
    for name in (
        "batch_size",
        "lr",
        "weight_decay",
        "warmup_steps",
        "min_lr_ratio",
        "grad_clip",
        "seed",
        "shift_pixels",
        "steps",
        "init_from",
        "task_weights",
        "store_weights",
        "amp",
        "token_drop",
        "token_keep",
        "token_keep_draw",
        "token_weighting",
        "layer_drop",
        "layer_drop_schedule",
        "token_masks",
        "dense_share",
        "feature_match",
        "ema_decay",
        "proprio_drop",
        "proprio_noise",
        "recovery_weight",
        "recovery_len",
        "regularise_recovery",
        "drop_foreshadowing",
    ):
        if name in saved and saved[name] != getattr(opts, name):
            raise ValueError(
                f"cannot resume {path!r}: option {name}={getattr(opts, name)!r} differs from the "
                f"checkpoint's {saved.get(name)!r}"
            )


def train_bc(
    config: VLAConfig | None,
    data: Any,
    options: BCOptions | None = None,
    *,
    instructions: Sequence[str] | None = None,
    resume: bool = True,
    evaluate: Callable[[Any, str, int, int], dict] | None = None,
) -> BCResult:
    """Train a :class:`DenseVLA` by behaviour cloning (diffusion ``eps``-MSE on action chunks).

    Args:
        config: model configuration of a new model (``VLAConfig()`` when None); when resuming,
            the checkpoint's is used (None accepted; a different one raises ``ValueError``).
        data: a :class:`BCDataset`, a ``ReplayBuffer`` or a ``TensorDict`` of demo frames.
        options: :class:`BCOptions`.

    Keyword Args:
        instructions: one per task id (the registered tasks' by default).
        resume: continue from ``options.checkpoint_path`` when it exists.
        evaluate: the closed-loop check, ``evaluate(policy, task, episodes, seed) -> dict``
            with ``success_rate`` (:func:`ac2vla_rl.eval.evaluate_success` by default).

    Returns:
        :class:`BCResult` (the model in eval mode, the step reached, the loss history).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.bc import BCOptions, train_bc
        >>> from ac2vla_rl.models import VLAConfig
        >>> cfg = VLAConfig(image_size=16, d_model=16, n_heads=2, n_layers=1, head_width=16,
        ...                 head_heads=2, max_text_tokens=4, text_dim=8)
        >>> td = TensorDict({"pixels": torch.zeros(8, 3, 16, 16, dtype=torch.uint8),
        ...     "proprio": torch.zeros(8, 9), "task_id": torch.zeros(8, 1, dtype=torch.long),
        ...     "action_chunk": torch.zeros(8, 16, 7)}, [8])
        >>> res = train_bc(cfg, td, BCOptions(steps=2, batch_size=4, progress=False))
        >>> res.step, len(res.history) > 0
        (2, True)
    """
    opts = options or BCOptions()
    dataset, state = _initial_state(config, data, opts, instructions=instructions, resume=resume)
    _train_steps(state, dataset, opts, evaluate)
    model = state.model if state.ema is None else state.ema.module
    model.eval()
    return BCResult(model, max(state.start, opts.steps), state.history, opts.checkpoint_path)


def check_ema_decay(decay: float) -> None:
    """Raise ``ValueError`` unless ``0 <= decay < 1`` (0: no weight average)."""
    if not 0.0 <= decay < 1.0:
        raise ValueError(
            f"ema_decay must be in [0, 1) (0 turns the weight average off, 0.999 averages over "
            f"about the last 1000 steps), got {decay!r}"
        )


def cpu_has_native_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX, as oneDNN reports it)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN: assume not
        return False


def check_amp(amp: bool, device: str | torch.device) -> None:
    """Warn when bfloat16 autocast (``amp``) would run on a CPU without native bfloat16: there
    every autocast matmul is emulated and a training step is many times slower (13 s against
    0.6 s per step of the teacher's recipe on a 2-core AMD EPYC with AVX2 only).

    Examples:
        >>> import warnings
        >>> from ac2vla_rl.bc import check_amp
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("error")
        ...     check_amp(False, "cpu")  # autocast off: nothing to say
    """
    if amp and torch.device(device).type == "cpu" and not cpu_has_native_bfloat16():
        warnings.warn(
            f"--amp on a CPU without native bfloat16 (capability "
            f"{torch.backends.cpu.get_cpu_capability()}, no AVX512-BF16/AMX): autocast is "
            "emulated and each step is many times slower; train with --no-amp here",
            stacklevel=2,
        )


def weight_average(model: DenseVLA, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """An exponential moving average of ``model``'s parameters, ``avg <- decay * avg +
    (1 - decay) * param`` at each ``update_parameters(model)`` (the first update copies them).

    Its ``module`` is a :class:`DenseVLA` (buffers as ``model``'s when it was made; behaviour
    cloning never changes them).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.bc import weight_average
        >>> lin = torch.nn.Linear(1, 1, bias=False)
        >>> avg = weight_average(lin, 0.5)
        >>> with torch.no_grad():
        ...     _ = lin.weight.fill_(0.0); avg.update_parameters(lin)
        ...     _ = lin.weight.fill_(2.0); avg.update_parameters(lin)
        >>> avg.module.weight.item()
        1.0
    """
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    check_ema_decay(decay)
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=False)


@dataclass
class _TrainState:
    """What a run trains from: the model, its optimizer, the first step and the history so far."""

    model: DenseVLA
    optimizer: torch.optim.Optimizer
    start: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    #: the weight average (``opts.ema_decay > 0``), else None
    ema: torch.optim.swa_utils.AveragedModel | None = None


def _initial_state(
    config: VLAConfig | None,
    data: Any,
    opts: BCOptions,
    *,
    instructions: Sequence[str] | None,
    resume: bool,
) -> tuple[BCDataset, _TrainState]:
    """The dataset and the state to train from: the trainer checkpoint's when resuming
    ``opts.checkpoint_path``, else a warm start from ``opts.init_from``, else a fresh model."""
    saved = _trainer_checkpoint(opts, config) if resume else None
    warm = None
    if saved is not None:
        config = VLAConfig.from_dict(dict(saved["config"]))
    elif opts.init_from is not None:
        warm = _warm_start(opts.init_from, config)
        config = warm.config
    config = VLAConfig() if config is None else config
    dataset = _dataset(data, config.chunk_len)
    if saved is not None:
        return dataset, _resumed_state(saved, config, opts)
    torch.manual_seed(opts.seed)
    if warm is not None:
        model = warm.to(opts.device)
    else:
        model = DenseVLA(config, instructions)
        model.set_proprio_stats(*dataset.proprio_stats())
        model.to(opts.device)
    ema = weight_average(model, opts.ema_decay) if opts.ema_decay > 0 else None
    return dataset, _TrainState(model, _make_optimizer(model, opts), ema=ema)


def _trainer_checkpoint(opts: BCOptions, config: VLAConfig | None) -> dict[str, Any] | None:
    """The trainer checkpoint at ``opts.checkpoint_path`` (None when there is none), checked
    against ``config`` and the options that change the trajectory."""
    path = opts.checkpoint_path
    if path is None or not Path(path).is_file():
        return None
    saved = load_checkpoint(path, "bc_trainer")
    if config is not None and config != VLAConfig.from_dict(dict(saved["config"])):
        raise ValueError(
            f"cannot resume {path!r}: its VLAConfig differs from the one given (use another "
            "trainer checkpoint (pretrain.py --train-checkpoint), or the same config)"
        )
    _check_options(saved["metadata"]["bc_options"], opts, path)
    return saved


def _resumed_state(saved: dict[str, Any], config: VLAConfig, opts: BCOptions) -> _TrainState:
    """Weights, optimizer, step, history and RNG states of a trainer checkpoint."""
    model = DenseVLA(config, embed_text=False)
    model.load_state_dict(saved["state_dict"])
    model.to(opts.device)
    opt = _make_optimizer(model, opts)
    opt.load_state_dict(saved["trainer"]["optimizer"])
    state = _TrainState(
        model, opt, int(saved["trainer"]["step"]), list(saved["trainer"]["history"])
    )
    if opts.ema_decay > 0:
        if "ema" not in saved["trainer"]:
            raise ValueError(
                "cannot resume a trainer checkpoint without a weight average with ema_decay > 0 "
                "(resume with ema_decay=0, or start another --train-checkpoint)"
            )
        state.ema = weight_average(model, opts.ema_decay)
        state.ema.module.load_state_dict(saved["trainer"]["ema"]["state_dict"])
        state.ema.n_averaged.fill_(int(saved["trainer"]["ema"]["n_averaged"]))
    _set_rng_state(saved["trainer"]["rng"])
    return state


def _dataset(data: Any, chunk_len: int) -> BCDataset:
    """``data`` as a :class:`BCDataset` whose action chunks hold ``chunk_len`` actions."""
    dataset = (
        data if isinstance(data, BCDataset) else BCDataset.from_source(data, chunk_len=chunk_len)
    )
    if dataset.chunk_len != chunk_len:
        raise ValueError(
            f"the data's action chunks hold {dataset.chunk_len} actions; the model predicts "
            f"chunk_len={chunk_len}"
        )
    return dataset


def _train_steps(
    state: _TrainState, dataset: BCDataset, opts: BCOptions, evaluate: Callable | None
) -> None:
    """Steps ``state.start .. opts.steps - 1``: log, check and checkpoint as ``opts`` says."""
    model, opt, history, ema = state.model, state.optimizer, state.history, state.ema
    check_token_drop(opts.token_drop, opts.token_keep)
    check_layer_drop(opts.layer_drop)
    check_dense_share(opts.dense_share, opts.token_drop)
    check_feature_match(opts.feature_match)
    check_ema_decay(opts.ema_decay)
    check_proprio_perturbation(opts.proprio_drop, opts.proprio_noise)
    check_recovery_weight(opts.recovery_weight, opts.recovery_len)
    check_amp(opts.amp, opts.device)
    if opts.token_weighting not in ("cells", "none"):
        raise ValueError(f"token_weighting must be cells or none, got {opts.token_weighting!r}")
    choices = {
        "token_keep_draw": TOKEN_KEEP_DRAWS,
        "layer_drop_schedule": LAYER_DROP_SCHEDULES,
        "token_masks": TOKEN_MASK_KINDS,
    }
    for name, allowed in choices.items():
        if getattr(opts, name) not in allowed:
            raise ValueError(
                f"{name} must be one of {', '.join(allowed)}, got {getattr(opts, name)!r}"
            )
    ckpt = opts.checkpoint_path
    model.train()
    frame_weights = _frame_weights(
        dataset,
        opts.task_weights,
        opts.store_weights,
        opts.recovery_weight,
        opts.recovery_len,
        drop_foreshadowing=opts.drop_foreshadowing,
    )
    in_window = None
    if not opts.regularise_recovery:
        in_window = recovery_window(dataset, opts.recovery_len)
    dev_type = torch.device(opts.device).type

    bar = None
    if opts.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=opts.steps, initial=state.start, desc="bc", dynamic_ncols=True)
    n = len(dataset)
    # the normalisation perturb_proprio uses: fixed buffers, read once
    proprio_mean, proprio_std = model.proprio_mean.cpu(), model.proprio_std.cpu()
    t_last, samples = time.perf_counter(), 0
    for step in range(state.start, opts.steps):
        gen = step_generator(opts.seed, step)
        if frame_weights is None:
            idx = torch.randint(0, n, (opts.batch_size,), generator=gen)
        else:
            idx = torch.multinomial(frame_weights, opts.batch_size, replacement=True, generator=gen)
        dense_rows = 0
        if in_window is not None:
            idx, dense_rows = recoveries_last(idx, in_window)
        batch = dataset.get(idx)
        batch["pixels"] = random_shift(batch["pixels"], opts.shift_pixels, gen)
        batch["proprio"] = perturb_proprio(
            batch["proprio"],
            proprio_mean,
            proprio_std,
            drop=opts.proprio_drop,
            noise=opts.proprio_noise,
            generator=gen,
        )
        batch = batch.to(opts.device)
        lr = _lr_at(opts, step)
        for group in opt.param_groups:
            group["lr"] = lr
        with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=opts.amp):
            loss = model.loss(
                batch,
                generator=gen,
                token_drop=opts.token_drop,
                token_keep=tuple(opts.token_keep),
                token_keep_draw=opts.token_keep_draw,
                layer_drop=opts.layer_drop,
                layer_drop_schedule=opts.layer_drop_schedule,
                token_masks=opts.token_masks,
                dense_share=opts.dense_share,
                dense_rows=dense_rows,
                cells=opts.token_weighting == "cells",
                feature_match=opts.feature_match,
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if opts.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), opts.grad_clip)
        opt.step()
        if ema is not None:
            ema.update_parameters(model)
        samples += opts.batch_size
        done = step + 1
        if done % opts.log_every == 0 or done == opts.steps:
            now = time.perf_counter()
            rate = samples / max(now - t_last, 1e-9)
            t_last, samples = now, 0
            history.append(
                {"step": done, "loss": float(loss.detach()), "lr": lr, "samples_per_s": rate}
            )
            if bar is not None:
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", samples_s=f"{rate:.1f}")
        if opts.eval_every and done % opts.eval_every == 0:
            judged = model if ema is None else ema.module
            history.append({"step": done, **_closed_loop(judged, opts, evaluate)})
            model.train()
        if ckpt is not None and (done % opts.checkpoint_every == 0 or done == opts.steps):
            _save(ckpt, model, opt, done, opts, history, ema)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()


def _warm_start(path: str, config: VLAConfig | None) -> DenseVLA:
    """The model of a policy or trainer checkpoint (its own config; a different one raises)."""
    model = load_dense_vla(path)
    if config is None or config == model.config:
        return model
    if _grows_mixer(model.config, config):
        return grow_vision_mixer(model, config.vision_mixer, config.vision_mixer_kernel)
    raise ValueError(
        f"cannot warm-start from {path!r}: its VLAConfig differs from the one given in more "
        "than vision_mixer (grown from 0 on a warm start) (pass config=None to take the "
        "checkpoint's)"
    )


def _grows_mixer(old: VLAConfig, new: VLAConfig) -> bool:
    """Whether ``new`` is ``old`` with token-mixing blocks added to a mixer-free encoder."""
    later = {"vision_mixer": new.vision_mixer, "vision_mixer_kernel": new.vision_mixer_kernel}
    return old.vision_mixer == 0 and new.vision_mixer > 0 and new == replace(old, **later)


def grow_vision_mixer(model: DenseVLA, blocks: int, kernel: int = 5) -> DenseVLA:
    """``model`` (no token mixing) with ``blocks`` fresh :class:`~ac2vla_rl.models.vision.
    TokenMixer` blocks added to its vision encoder; they start as the identity, so the new
    model computes what ``model`` computes until it is trained.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.bc import grow_vision_mixer
        >>> from ac2vla_rl.models import DenseVLA, VLAConfig
        >>> vla = DenseVLA(VLAConfig(d_model=32, n_heads=2, n_layers=2))
        >>> grown = grow_vision_mixer(vla, 2)
        >>> px = torch.zeros(1, 3, 84, 84, dtype=torch.uint8)
        >>> grown.config.vision_mixer, torch.equal(grown.encode_vision(px), vla.encode_vision(px))
        (2, True)
    """
    if model.config.vision_mixer:
        raise ValueError(f"the model has {model.config.vision_mixer} mixing blocks already")
    config = replace(model.config, vision_mixer=blocks, vision_mixer_kernel=kernel)
    grown = DenseVLA(config, embed_text=False)
    p = next(model.parameters())
    grown.to(device=p.device, dtype=p.dtype)
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("vision.mixer.") for k in missing):
        raise RuntimeError(f"unexpected keys growing the mixer: {missing} {unexpected}")
    return grown


def check_recovery_weight(weight: float, length: int) -> None:
    """``recovery_weight`` finite and > 0, ``recovery_len`` >= 1, else a ValueError saying so.

    Examples:
        >>> from ac2vla_rl.bc import check_recovery_weight
        >>> check_recovery_weight(1.0, 12)
        >>> check_recovery_weight(0.0, 12)
        Traceback (most recent call last):
        ...
        ValueError: recovery_weight must be a finite weight > 0 (1: off) and recovery_len an integer >= 1, got recovery_weight=0.0, recovery_len=12
    """
    ok_weight = isinstance(weight, int | float) and math.isfinite(weight) and weight > 0
    ok_len = isinstance(length, int) and not isinstance(length, bool) and length >= 1
    if not (ok_weight and ok_len):
        raise ValueError(
            "recovery_weight must be a finite weight > 0 (1: off) and recovery_len an integer "
            f">= 1, got recovery_weight={weight!r}, recovery_len={length!r}"
        )


def recovery_window(dataset: BCDataset, recovery_len: int) -> torch.Tensor:
    """Per frame of ``dataset``: True in the first ``recovery_len`` frames of a recovery
    (:func:`recovery_age` in ``[0, recovery_len)``), the frames ``BCOptions.recovery_weight``
    draws more often. A ValueError when the frames carry no expert phase.

    Example:
        >>> import torch
        >>> from ac2vla_rl.bc import recovery_window
        >>> class Frames:  # any dataset with a ``recovery`` age per frame
        ...     recovery = torch.tensor([-1, 0, 1, 2, -1])
        >>> recovery_window(Frames(), 2).tolist()
        [False, True, True, False, False]
    """
    if dataset.recovery is None:
        raise ValueError(
            "the recovery frames need the expert's phase per frame (the demonstration stores of "
            "train/collect.py record it as expert_phase); this data has none"
        )
    age = dataset.recovery
    return (age >= 0) & (age < recovery_len)


def recoveries_last(idx: torch.Tensor, in_window: torch.Tensor) -> tuple[torch.Tensor, int]:
    """``idx`` (drawn frame indices) reordered so that the frames with ``in_window[idx]``
    come last, each part in its drawn order, and how many they are: the batch rows that
    :meth:`~ac2vla_rl.models.DenseVLA.loss` keeps dense as its ``dense_rows``.

    Example:
        >>> import torch
        >>> from ac2vla_rl.bc import recoveries_last
        >>> recoveries_last(torch.tensor([4, 1, 3, 0]), torch.tensor([True, False, False, True, False]))
        (tensor([4, 1, 3, 0]), 2)
        >>> recoveries_last(torch.tensor([0, 1, 3, 4]), torch.tensor([True, False, False, True, False]))
        (tensor([1, 4, 0, 3]), 2)
    """
    rec = in_window[idx]
    return torch.cat([idx[~rec], idx[rec]]), int(rec.sum())


def _frame_weights(
    dataset: BCDataset,
    task_weights: Sequence[float] | None,
    store_weights: Sequence[float] | None = None,
    recovery_weight: float = 1.0,
    recovery_len: int = 12,
    *,
    drop_foreshadowing: bool = False,
) -> torch.Tensor | None:
    """Per-frame sampling weights: the frame's task weight times its store's, times
    ``recovery_weight`` in a recovery's first ``recovery_len`` frames, 0 on
    :func:`foreshadowing` frames with ``drop_foreshadowing`` (None: uniform)."""
    recovery = recovery_weight != 1.0
    drop = drop_foreshadowing and dataset.foreshadow is not None and bool(dataset.foreshadow.any())
    if recovery and dataset.recovery is None:
        raise ValueError(
            "recovery_weight needs the expert's phase per frame (the demonstration stores of "
            "train/collect.py hold it as expert_phase); this data has none"
        )
    if task_weights is None and store_weights is None and not recovery and not drop:
        return None
    per_frame = torch.ones(len(dataset), dtype=torch.double)
    if task_weights is not None:
        task = dataset.frames["task_id"].reshape(len(dataset)).long()
        per_frame = per_frame * _indexed_weights("task_weights", task_weights, task, "task ids")
    if store_weights is not None:
        store = dataset.store
        if store is None:
            store = torch.zeros(len(dataset), dtype=torch.long)  # one store
        per_frame = per_frame * _indexed_weights(
            "store_weights", store_weights, store, "demonstration stores (numbered from 0)"
        )
    if recovery:
        age = dataset.recovery
        in_window = (age >= 0) & (age < recovery_len)
        per_frame = torch.where(in_window, per_frame * float(recovery_weight), per_frame)
    if drop:
        per_frame = torch.where(dataset.foreshadow, 0.0, per_frame)
    if float(per_frame.sum()) <= 0:
        raise ValueError("task_weights and store_weights give every frame of the data weight 0")
    return per_frame


def _indexed_weights(
    name: str, weights: Sequence[float], index: torch.Tensor, what: str
) -> torch.Tensor:
    """``weights[index]``, checked: finite weights >= 0, one per index value present."""
    w = torch.as_tensor([float(x) for x in weights], dtype=torch.double)
    if w.dim() != 1 or w.numel() == 0 or bool((w < 0).any()) or not bool(torch.isfinite(w).all()):
        raise ValueError(f"{name} must be a non-empty list of finite weights >= 0, got {weights}")
    if int(index.max()) >= w.numel() or int(index.min()) < 0:
        raise ValueError(
            f"{name} has {w.numel()} entries but the data holds {what} "
            f"{int(index.min())}..{int(index.max())}"
        )
    return w[index]


def _closed_loop(model: DenseVLA, opts: BCOptions, evaluate) -> dict[str, float]:
    """Success rate per eval task; the global RNG states are restored afterwards."""
    from ac2vla_rl.policy import DenseVLAPolicy

    if evaluate is None:
        from ac2vla_rl.eval import evaluate_success

        def evaluate(policy, task, episodes, seed):
            return evaluate_success(
                policy,
                task,
                episodes=episodes,
                seed=seed,
                image_size=model.config.image_size,
                max_steps=opts.eval_max_steps,
            )

    rng = _rng_state()
    model.eval()
    out = {}
    try:
        policy = DenseVLAPolicy(model, seed=opts.seed)
        for task in opts.eval_tasks:
            out[f"success/{task}"] = float(
                evaluate(policy, task, opts.eval_episodes, opts.seed)["success_rate"]
            )
    finally:
        _set_rng_state(rng)
    return out


def options_from_dict(data: dict[str, Any]) -> BCOptions:
    """:class:`BCOptions` from a plain dict (unknown keys raise ``ValueError``)."""
    return dataclass_from_dict(BCOptions, data)
