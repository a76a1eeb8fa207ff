"""Chunk-stride: plan a chunk with the dense teacher every ``K`` steps, execute it open loop between.

What every action-chunking policy does to save compute (ACT, Diffusion Policy's
``n_action_steps``, pi0): on an env's first step and every ``stride`` steps after it, the dense
teacher runs in full (vision, backbone, DiT head) and its action chunk ``[H+1, A]`` is stored;
on the steps in between nothing runs (no vision, router, backbone or head): the env executes
the next action of its stored chunk (:func:`~ac2vla_rl.models.action_head.shift_chunk` by the
chunk's age). It is the strongest simple baseline of the suite, and blind to anything that
changes while a chunk runs (the perturbed suite).

The chunk, its age and the counts live in the env's cognition-cache state
(:class:`~ac2vla_rl.transforms.CognitionCacheTransform`, one slot), so they are per env and
reset with each env's episode (partial resets of a ``ParallelEnv`` included), as for the other
cache methods. The route keys of a step: a step that plans counts the dense FLOPs and keeps
every token and layer; one that does not reports ``cache_request`` and ``cache_hit`` True (it
reuses the chunk), no tokens and no layers, and 0 FLOPs.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.cache import CacheState
    >>> from ac2vla_rl.models.chunk_stride import plan_due
    >>> cache = CacheState.empty(3, slots=1, dim=4)
    >>> cache = cache._replace(valid=torch.tensor([[False], [True], [True]]),
    ...                        age=torch.tensor([[0], [2], [3]]))
    >>> plan_due(cache, stride=4).tolist()  # empty, age 2 (lag 3), age 3 (lag 4)
    [True, False, True]
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ac2vla_rl.models.action_head import shift_chunk
from ac2vla_rl.models.cache import CacheState, cache_update
from ac2vla_rl.models.flops import head_flops, other_flops, vision_flops
from ac2vla_rl.models.routable import RoutableVLA

__all__ = ["ChunkStrideStep", "chunk_stride_step", "plan_due"]


class ChunkStrideStep(NamedTuple):
    """One chunk-stride step of ``B`` envs: the chunk each executes ``[B, H+1, A]`` (its first
    action now), the feature ``z`` ``[B, d]`` it was planned from, ``plan`` bool ``[B]`` (the
    teacher ran), the counted FLOPs float64 ``[B]`` and the new :class:`CacheState`."""

    chunk: torch.Tensor
    z: torch.Tensor
    plan: torch.Tensor
    flops: torch.Tensor
    cache: CacheState


def plan_due(cache: CacheState, stride: int) -> torch.Tensor:
    """bool ``[B]``: the envs that plan this step: no stored chunk yet (an episode's first
    step), or a stored chunk planned ``stride`` steps ago (its lag, ``age + 1``, reached
    ``stride``)."""
    valid, age = cache.valid[:, 0], cache.age[:, 0]
    return ~valid | (age + 1 >= stride)


def chunk_stride_step(
    teacher: RoutableVLA,
    stride: int,
    pixels: torch.Tensor,
    proprio: torch.Tensor,
    task_id: torch.Tensor,
    cache: CacheState,
    *,
    generator: torch.Generator | None = None,
    ddim_steps: int | None = None,
) -> ChunkStrideStep:
    """One control step of chunk-stride for a batch of envs (module docstring).

    The envs that plan (:func:`plan_due`) run the dense ``teacher`` as a sub-batch (the same
    ``forward_z`` and ``sample_actions`` as :class:`~ac2vla_rl.policy.DenseVLAPolicy`, compiled
    graphs included); the others execute their stored chunk advanced by its lag and run
    nothing.
    """
    t, cfg = teacher, teacher.config
    b, dev = pixels.shape[0], pixels.device
    plan = plan_due(cache, stride)
    lag = torch.where(plan, torch.zeros_like(cache.age[:, 0]), cache.age[:, 0] + 1)
    chunk = shift_chunk(cache.chunk[:, 0], lag)
    z = cache.z[:, 0].clone()
    flops = torch.zeros(b, dtype=torch.float64, device=dev)
    idx = plan.nonzero().reshape(-1)
    if idx.numel():
        sub = (lambda x: x) if idx.numel() == b else (lambda x: x[idx])
        z_p = t.forward_z(sub(pixels), sub(proprio), sub(task_id))
        chunk_p = t.sample_actions(z_p, generator=generator, steps=ddim_steps)
        z[idx] = z_p.to(z.dtype)
        chunk = chunk.to(chunk_p.dtype)
        chunk[idx] = chunk_p
        # the dense step's FLOPs (dense_step_flops with each sample's instruction length)
        n_text = t.instruction_lengths(sub(task_id))
        fixed = vision_flops(cfg) + other_flops(cfg) + head_flops(cfg, 1, ddim_steps)
        backbone = t.backbone_flops(n_text + cfg.n_vision + 2, cfg.n_layers)
        flops[idx] = fixed + backbone.to(flops.dtype)
    none = torch.full((b,), -1, dtype=torch.long, device=dev)
    new = cache_update(
        cache.z,
        cache.key,
        cache.valid,
        cache.age,
        cache.key[:, 0],
        z,
        hit_slot=none,
        write=plan,
        refresh_hits=False,
        chunk=cache.chunk,
        new_chunk=chunk,
    )
    reuse = (~plan)[:, None].long()
    new_cache = CacheState(*new[:4], cache.hits + reuse, cache.requests + reuse, new[4])
    return ChunkStrideStep(chunk, z, plan, flops, new_cache)
