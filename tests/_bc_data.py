"""The tiny behaviour-cloning fixtures the BC tests share.

A 16-pixel, one-layer teacher configuration (:data:`CFG`) and a synthetic demonstration buffer
whose actions are set by the image (:func:`demos`), so a short training run can show its loss
fall::

    from _bc_data import CFG, demos

    rb = demos(3, 5)  # 3 episodes of 5 frames
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

from ac2vla_rl.models import VLAConfig

__all__ = ["CFG", "demos"]

CFG = VLAConfig(
    image_size=16,
    d_model=16,
    n_heads=2,
    n_layers=1,
    head_width=16,
    head_heads=2,
    max_text_tokens=6,
    text_dim=8,
    chunk_len=4,
    diffusion_steps=20,
    ddim_steps=4,
)


def demos(n_episodes: int = 3, length: int = 5, phase: list[int] | None = None) -> ReplayBuffer:
    """A tiny synthetic demo buffer: episodes of ``length`` frames, actions set by the image;
    with ``phase`` (``length`` expert phases), every episode's frames carry those as
    ``expert_phase``."""
    g = torch.Generator().manual_seed(0)
    n = n_episodes * length
    pixels = torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8, generator=g)
    step = torch.arange(n) % length
    action = torch.stack([(pixels[:, c].float().mean((1, 2)) / 128 - 1) for c in range(3)], -1)
    action = torch.cat([action, (step[:, None] / length).expand(n, 4)], -1)
    td = TensorDict(
        {
            "pixels": pixels,
            "proprio": torch.randn(n, 9, generator=g),
            "task_id": (torch.arange(n) // length % 4)[:, None],
            "action": action,
            "episode": torch.arange(n) // length,
            "step": step,
        },
        [n],
    )
    if phase is not None:
        td["expert_phase"] = torch.tensor(list(phase) * n_episodes)[:, None]
    rb = ReplayBuffer(
        storage=LazyTensorStorage(n), sampler=SliceSampler(slice_len=2, traj_key="episode")
    )
    rb.extend(td)
    return rb
