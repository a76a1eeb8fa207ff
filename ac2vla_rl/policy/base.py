"""What the dense and the routed policy share: device, config, noise, ensembling and the writer
of the action, gate and route keys.

:class:`VLAPolicyBase` is a ``TensorDictModule`` base: a subclass holds its network in
``self.model``, names the :class:`~ac2vla_rl.models.DenseVLA` that sets the device in
:attr:`VLAPolicyBase.vla`, and turns a step's :class:`~ac2vla_rl.models.routed.RoutedStep` into
tensordict entries with :meth:`VLAPolicyBase.write_step` (one writer for both policies, so dense
and routed runs log alike).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ac2vla_rl.keys import (
    ACTION,
    ACTION_CHUNK,
    CACHE,
    CACHE_HIT,
    CACHE_REQUEST,
    FLOPS,
    LAYER_MASK,
    LAYER_PROBS,
    P_CACHE,
    P_FULL,
    TOKEN_MASK,
    TOKEN_SCORES,
)
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.ensemble import AdaptiveEnsembler
from ac2vla_rl.models.routed import RoutedStep
from ac2vla_rl.models.vla import DenseVLA

__all__ = ["VLAPolicyBase", "ensembled_action", "episode_starts", "flatten_observation"]


def flatten_observation(
    tensordict: TensorDictBase, config: VLAConfig, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Size, torch.device]:
    """``pixels`` ``[B, 3, H, W]``, ``proprio`` ``[B, P]``, ``task_id`` ``[B, 1]`` on ``device``
    from a tensordict of any batch shape, with that batch shape and the input's device."""
    pixels = tensordict.get("pixels")
    px = pixels.reshape(-1, *pixels.shape[-3:]).to(device)
    proprio = tensordict.get("proprio").reshape(-1, config.proprio_dim).to(device)
    task_id = tensordict.get("task_id").reshape(-1, 1).to(device)
    return px, proprio, task_id, pixels.shape[:-3], pixels.device


def episode_starts(tensordict: TensorDictBase, n: int, device: torch.device) -> torch.Tensor:
    """``[n]`` bool on ``device``: the samples that start an episode (``is_init`` True or
    ``step_count`` 0; all False when the input has neither key)."""
    starts = torch.zeros(n, dtype=torch.bool, device=device)
    count = tensordict.get("step_count", None)
    if count is not None:
        starts |= count.reshape(n).to(device) == 0
    init = tensordict.get("is_init", None)
    if init is not None:
        starts |= init.reshape(n).to(device, torch.bool)
    return starts


def ensembled_action(
    ensembler: AdaptiveEnsembler, tensordict: TensorDictBase, chunk: torch.Tensor
) -> torch.Tensor:
    """The ensembled action ``[n, A]`` of this step's chunks ``[n, H+1, A]``: the envs that
    start an episode (:func:`episode_starts`) forget their earlier chunks first; a batch of
    another size starts afresh."""
    if ensembler.batch_size not in (None, chunk.shape[0]):
        ensembler.reset()
    ensembler.reset(episode_starts(tensordict, chunk.shape[0], chunk.device))
    return ensembler.update(chunk)


class VLAPolicyBase(TensorDictModuleBase):
    """Base of :class:`~ac2vla_rl.policy.DenseVLAPolicy` and
    :class:`~ac2vla_rl.policy.RoutedVLAPolicy` (module docstring).

    Keyword Args:
        seed: seeds the policy's own DDIM noise generator (``None``: the global RNG).
        ddim_steps: DDIM steps (the config's when None).
        ensemble: CogACT adaptive ensembling of overlapping chunks per env (an env's history is
            reset where ``step_count`` is 0 or ``is_init`` is True).
        ensemble_alpha: the ensembling temperature.
        compile: run inference through compiled graphs
            (:meth:`DenseVLA.compile_inference <ac2vla_rl.models.DenseVLA.compile_inference>`:
            the vision encoder, the backbone blocks, the DDIM loop); the first steps of each
            new shape build the graphs (warm-up).
        compile_mode: the ``torch.compile`` mode (None: CUDA graphs on CUDA, the default
            elsewhere).

    A subclass sets ``self.model`` before calling :meth:`setup`.
    """

    model: torch.nn.Module

    def setup(
        self,
        *,
        seed: int | None,
        ddim_steps: int | None,
        ensemble: bool,
        ensemble_alpha: float,
        device: torch.device | str | None,
        compile: bool = False,
        compile_mode: str | None = None,
    ) -> None:
        """Move the model to ``device``, set up noise and ensembling, and compile it when
        asked."""
        if device is not None:
            self.model.to(device)
        if compile:
            self.vla.compile_inference(mode=compile_mode)
        self.ddim_steps = ddim_steps
        self.ensembler = (
            AdaptiveEnsembler(self.config.chunk_len, ensemble_alpha) if ensemble else None
        )
        self.generator: torch.Generator | None = None
        self.reset_noise(seed)

    @property
    def vla(self) -> DenseVLA:
        """The dense network (the teacher, for a routed policy)."""
        raise NotImplementedError

    @property
    def compiled(self) -> bool:
        """True when inference runs through compiled graphs (``compile=True``)."""
        return self.vla.compiled is not None

    @property
    def config(self) -> VLAConfig:
        """The (teacher's) configuration."""
        return self.vla.config

    @property
    def device(self) -> torch.device:
        """The device the model runs on."""
        return self.vla.readout_token(1).device

    def reset_noise(self, seed: int | None) -> None:
        """Reseed the policy's noise generator (``None``: use the global RNG)."""
        self.generator = (
            None if seed is None else torch.Generator(device=self.device).manual_seed(int(seed))
        )

    def _apply(self, fn, *args, **kwargs):  # keep the generator on the model's device
        out = super()._apply(fn, *args, **kwargs)
        if self.generator is not None and self.generator.device != self.device:
            self.generator = torch.Generator(device=self.device).manual_seed(
                self.generator.initial_seed()
            )
        return out

    def write_step(
        self,
        tensordict: TensorDictBase,
        step: RoutedStep,
        lead: torch.Size,
        out_device: torch.device,
    ) -> TensorDictBase:
        """Write ``action`` (the chunk's first action, or the ensembled one, clipped to
        ``[-1, 1]``), ``action_chunk``, the gate and route keys, and ``("next", "cache", ...)``
        when the step carries a cache, reshaped to the batch shape ``lead`` on ``out_device``."""
        action = step.chunk[:, 0]
        if self.ensembler is not None:
            action = ensembled_action(self.ensembler, tensordict, step.chunk)
        values = {
            ACTION: action.clamp(-1.0, 1.0),
            ACTION_CHUNK: step.chunk,
            P_CACHE: step.p_cache,
            TOKEN_SCORES: step.token_scores,
            LAYER_PROBS: step.layer_probs,
            CACHE_REQUEST: step.request,
            CACHE_HIT: step.hit,
            TOKEN_MASK: step.token_mask,
            LAYER_MASK: step.layer_mask,
            FLOPS: step.flops,
        }
        if step.p_full is not None:
            values[P_FULL] = step.p_full
        if step.cache is not None:
            for name, value in step.cache._asdict().items():
                values[("next", CACHE, name)] = value
        for key, value in values.items():
            tensordict.set(key, value.reshape(*lead, *value.shape[1:]).to(out_device))
        return tensordict
