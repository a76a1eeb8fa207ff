"""The dense VLA as a TorchRL policy (a ``TensorDictModule``), and its checkpoint files.

:class:`DenseVLAPolicy` reads ``pixels``, ``proprio`` and ``task_id`` and writes ``action``,
``action_chunk`` and the gate/route keys of ``DESIGN.md`` with their dense values (everything
kept), so a dense policy and a routed one are interchangeable in every pipeline. The action
context (``prev_action``, ``action_delta``, ``action_delta_norm``, ``step_count``) and the cache
entries may be present in the input: the dense policy ignores them.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.models import VLAConfig
    >>> from ac2vla_rl.policy import DenseVLAPolicy
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
    >>> policy = DenseVLAPolicy(config=cfg, seed=0)
    >>> td = TensorDict({"pixels": torch.zeros(3, 84, 84, dtype=torch.uint8),
    ...                  "proprio": torch.zeros(9), "task_id": torch.tensor([0])}, [])
    >>> out = policy(td)
    >>> out["action"].shape, out["action_chunk"].shape, out["route", "token_mask"].shape
    (torch.Size([7]), torch.Size([16, 7]), torch.Size([100]))
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ac2vla_rl.models.checkpoint import atomic_save, read_checkpoint
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.ensemble import AdaptiveEnsembler
from ac2vla_rl.models.flops import dense_step_flops
from ac2vla_rl.models.vla import DenseVLA

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "DenseVLAPolicy",
    "GATE_KEYS",
    "dense_vla_from_dict",
    "ensembled_action",
    "episode_starts",
    "flatten_observation",
    "ROUTE_KEYS",
    "load_dense_vla",
]

CHECKPOINT_FORMAT = "ac2vla_rl.dense_vla"
CHECKPOINT_VERSION = 1
#: gate outputs (scores in [0, 1])
GATE_KEYS = (("gates", "cache"), ("gates", "tokens"), ("gates", "layers"))
#: route outputs (decisions and the step's counted FLOPs)
ROUTE_KEYS = (
    ("route", "cache_request"),
    ("route", "cache_hit"),
    ("route", "token_mask"),
    ("route", "layer_mask"),
    ("route", "flops"),
)


def load_dense_vla(path: str | os.PathLike, device: torch.device | str | None = None) -> DenseVLA:
    """Build a :class:`DenseVLA` from a checkpoint written by :meth:`DenseVLAPolicy.save_checkpoint`.

    Also reads the trainer's checkpoints (:func:`ac2vla_rl.bc.train_bc`), which embed one.

    Raises:
        FileNotFoundError: no file.
        ValueError: corrupt file, wrong format or version, missing keys, an invalid config, or
            weights that do not fit the config (the message names the mismatched entries).
    """
    return dense_vla_from_dict(
        read_checkpoint(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION), path, device
    )


def dense_vla_from_dict(
    data: dict[str, Any], path: str | os.PathLike, device: torch.device | str | None = None
) -> DenseVLA:
    """The :class:`DenseVLA` of an already read and checked checkpoint dict (``path`` names it in
    errors); :func:`load_dense_vla` without reading the file again."""
    try:
        config = VLAConfig.from_dict(dict(data["config"]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{str(path)!r} has an invalid VLAConfig: {err}") from err
    model = DenseVLA(config, embed_text=False)
    try:
        model.load_state_dict(data["state_dict"], strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"{str(path)!r}: the weights do not fit the checkpoint's config: {err}"
        ) from err
    return model.to(device) if device is not None else model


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


class DenseVLAPolicy(TensorDictModuleBase):
    """Dense VLA policy: every vision token, every layer, a fresh backbone pass every step.

    Args:
        model: the network; a new :class:`DenseVLA` of ``config`` when None.

    Keyword Args:
        config: configuration of a new model (ignored when ``model`` is given).
        seed: seeds the policy's own noise generator (same seed and inputs, same actions);
            ``None`` draws the DDIM noise from the global RNG.
        device: device to run on (the model is moved there); the input's tensors are moved
            to it and the outputs are written back on the input's device.
        ensemble: CogACT adaptive action ensembling of overlapping chunks, per env of the
            batch (an env's history is reset where ``step_count`` is 0 or ``is_init`` is True
            in the input: wrap the env with ``StepCounter`` or ``InitTracker``).
        ensemble_alpha: the ensembling temperature.
        ddim_steps: DDIM steps (``config.ddim_steps`` when None).

    Keys: in ``pixels`` uint8 ``[*B, 3, H, W]``, ``proprio`` ``[*B, P]``, ``task_id``
    ``[*B, 1]``; out ``action`` ``[*B, A]`` (first action of the chunk, clipped to ``[-1, 1]``),
    ``action_chunk`` ``[*B, H+1, A]``, ``("gates", "cache")`` ``[*B, 1]`` = 0, ``("gates",
    "tokens")`` ``[*B, N_v]`` = 1, ``("gates", "layers")`` ``[*B, L]`` = 1, ``("route",
    "cache_request")``/``("route", "cache_hit")`` bool ``[*B, 1]`` False, ``("route",
    "token_mask")`` bool ``[*B, N_v]`` True, ``("route", "layer_mask")`` bool ``[*B, L]`` True,
    ``("route", "flops")`` float ``[*B, 1]``: the analytic FLOPs of the sample's dense step.

    Examples:
        >>> import torch, tempfile, os
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.models import VLAConfig
        >>> from ac2vla_rl.policy import DenseVLAPolicy
        >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
        >>> policy = DenseVLAPolicy(config=cfg, seed=0)
        >>> td = TensorDict({"pixels": torch.zeros(2, 3, 84, 84, dtype=torch.uint8),
        ...                  "proprio": torch.zeros(2, 9),
        ...                  "task_id": torch.tensor([[0], [1]])}, [2])
        >>> policy(td)["action"].shape
        torch.Size([2, 7])
        >>> path = os.path.join(tempfile.mkdtemp(), "dense.pt")
        >>> policy.save_checkpoint(path)
        >>> DenseVLAPolicy.from_checkpoint(path, seed=0).config == cfg
        True
    """

    in_keys = ["pixels", "proprio", "task_id"]
    out_keys = ["action", "action_chunk", *GATE_KEYS, *ROUTE_KEYS]

    def __init__(
        self,
        model: DenseVLA | None = None,
        *,
        config: VLAConfig | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
        ensemble: bool = False,
        ensemble_alpha: float = 0.1,
        ddim_steps: int | None = None,
    ):
        super().__init__()
        self.model = model if model is not None else DenseVLA(config)
        if device is not None:
            self.model.to(device)
        self.ddim_steps = ddim_steps
        self.ensembler = (
            AdaptiveEnsembler(self.config.chunk_len, ensemble_alpha) if ensemble else None
        )
        self.generator: torch.Generator | None = None
        self.reset_noise(seed)
        self._flops_cache: dict[int, float] = {}
        # this step's analytic FLOPs for each task_id, built once: the per-step path only indexes
        lengths = self.model.text.mask.sum(-1).tolist()
        self.register_buffer(
            "_flops_by_task",
            torch.tensor([[self.step_flops(int(n))] for n in lengths], dtype=torch.float32),
            persistent=False,
        )
        self._flops_by_task = self._flops_by_task.to(self.device)
        self.eval()  # a policy acts; training goes through DenseVLA.loss

    @property
    def config(self) -> VLAConfig:
        """The model's configuration."""
        return self.model.config

    @property
    def device(self) -> torch.device:
        """The device the model runs on."""
        return self.model.cognition.device

    def reset_noise(self, seed: int | None) -> None:
        """Reseed the policy's noise generator (``None``: use the global RNG)."""
        if seed is None:
            self.generator = None
        else:
            self.generator = torch.Generator(device=self.device).manual_seed(int(seed))

    def _apply(self, fn, *args, **kwargs):  # keep the generator on the model's device
        out = super()._apply(fn, *args, **kwargs)
        if self.generator is not None and self.generator.device != self.device:
            state = self.generator.initial_seed()
            self.generator = torch.Generator(device=self.device).manual_seed(state)
        return out

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        dev = self.device
        px, proprio, task_id, lead, out_device = flatten_observation(tensordict, cfg, dev)
        model = self.model
        z = model.forward_z(px, proprio, task_id)
        chunk = model.sample_actions(z, generator=self.generator, steps=self.ddim_steps)
        action = chunk[:, 0]
        if self.ensembler is not None:
            action = ensembled_action(self.ensembler, tensordict, chunk)
        n = px.shape[0]
        ones = torch.ones
        out = {
            "action": action.clamp(-1.0, 1.0),
            "action_chunk": chunk,
            ("gates", "cache"): torch.zeros(n, 1, device=dev),
            ("gates", "tokens"): ones(n, cfg.n_vision, device=dev),
            ("gates", "layers"): ones(n, cfg.n_layers, device=dev),
            ("route", "cache_request"): torch.zeros(n, 1, dtype=torch.bool, device=dev),
            ("route", "cache_hit"): torch.zeros(n, 1, dtype=torch.bool, device=dev),
            ("route", "token_mask"): ones(n, cfg.n_vision, dtype=torch.bool, device=dev),
            ("route", "layer_mask"): ones(n, cfg.n_layers, dtype=torch.bool, device=dev),
            ("route", "flops"): self._step_flops(task_id),
        }
        for key, value in out.items():
            tensordict.set(key, value.reshape(*lead, *value.shape[1:]).to(out_device))
        return tensordict

    def step_flops(self, n_text: int) -> float:
        """Analytic FLOPs of one dense step (batch 1) with ``n_text`` instruction tokens."""
        if n_text not in self._flops_cache:
            split = dense_step_flops(self.config, n_text=n_text, steps=self.ddim_steps)
            self._flops_cache[n_text] = float(split["total"])
        return self._flops_cache[n_text]

    def _step_flops(self, task_id: torch.Tensor) -> torch.Tensor:
        return self._flops_by_task[task_id.reshape(-1)]

    # -- checkpoints -------------------------------------------------------------------
    def checkpoint_dict(self, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
        """The checkpoint content: format, version, config (plain dict), state dict, metadata."""
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "metadata": dict(metadata or {}),
        }

    def save_checkpoint(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None):
        """Write the checkpoint atomically (temporary file, then ``os.replace``)."""
        atomic_save(self.checkpoint_dict(metadata), path)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, *, device: torch.device | str | None = None, **kwargs
    ) -> DenseVLAPolicy:
        """Load a policy (see :func:`load_dense_vla` for the errors); ``kwargs`` go to ``__init__``."""
        return cls(load_dense_vla(path), device=device, **kwargs)
