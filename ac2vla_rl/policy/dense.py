"""The dense VLA as a TorchRL policy (a ``TensorDictModule``), and its checkpoint files.

:class:`DenseVLAPolicy` reads ``pixels``, ``proprio`` and ``task_id`` and writes ``action``,
``action_chunk`` and the gate/route keys of ``docs/design.md`` with their dense values (everything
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

from ac2vla_rl.keys import GATE_KEYS, ROUTE_KEYS
from ac2vla_rl.models.checkpoint import load_checkpoint, save_checkpoint
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.flops import dense_step_flops
from ac2vla_rl.models.routed import RoutedStep
from ac2vla_rl.models.vla import DenseVLA
from ac2vla_rl.policy.base import VLAPolicyBase, flatten_observation

__all__ = ["DenseVLAPolicy", "dense_vla_from_dict", "load_dense_vla"]


def load_dense_vla(path: str | os.PathLike, device: torch.device | str | None = None) -> DenseVLA:
    """Build a :class:`DenseVLA` from a checkpoint written by :meth:`DenseVLAPolicy.save_checkpoint`.

    Also reads the trainer's checkpoints (:func:`ac2vla_rl.bc.train_bc`), which embed one.

    Raises:
        FileNotFoundError: no file.
        ValueError: corrupt file, wrong format or version, missing keys, an invalid config, or
            weights that do not fit the config (the message names the mismatched entries).
    """
    return dense_vla_from_dict(load_checkpoint(path, "teacher"), path, device)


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


class DenseVLAPolicy(VLAPolicyBase):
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
        compile: run through compiled graphs (vision, backbone blocks, the DDIM loop; see
            :class:`~ac2vla_rl.models.compiled.CompiledVLA`); actions equal the eager ones to
            float tolerance.
        compile_mode: the ``torch.compile`` mode (None: CUDA graphs on CUDA).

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
        compile: bool = False,
        compile_mode: str | None = None,
    ):
        super().__init__()
        self.model = model if model is not None else DenseVLA(config)
        self.setup(
            seed=seed,
            ddim_steps=ddim_steps,
            ensemble=ensemble,
            ensemble_alpha=ensemble_alpha,
            device=device,
            compile=compile,
            compile_mode=compile_mode,
        )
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
    def vla(self) -> DenseVLA:
        """The network."""
        return self.model

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        px, proprio, task_id, lead, out_device = flatten_observation(tensordict, cfg, self.device)
        z = self.model.forward_z(px, proprio, task_id)
        chunk = self.model.sample_actions(z, generator=self.generator, steps=self.ddim_steps)
        step = RoutedStep.dense(chunk, z, self._step_flops(task_id), cfg.n_vision, cfg.n_layers)
        return self.write_step(tensordict, step, lead, out_device)

    def step_flops(self, n_text: int) -> float:
        """Analytic FLOPs of one dense step (batch 1) with ``n_text`` instruction tokens."""
        if n_text not in self._flops_cache:
            split = dense_step_flops(self.config, n_text=n_text, steps=self.ddim_steps)
            self._flops_cache[n_text] = float(split["total"])
        return self._flops_cache[n_text]

    def _step_flops(self, task_id: torch.Tensor) -> torch.Tensor:
        return self._flops_by_task[task_id.reshape(-1)]

    # -- checkpoints -------------------------------------------------------------------
    def save_checkpoint(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None):
        """Write the teacher checkpoint atomically (:func:`~ac2vla_rl.models.checkpoint.save_checkpoint`)."""
        save_checkpoint(
            path,
            "teacher",
            config=self.config.to_dict(),
            state_dict=self.model.state_dict(),
            metadata=metadata,
        )

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, *, device: torch.device | str | None = None, **kwargs
    ) -> DenseVLAPolicy:
        """Load a policy (see :func:`load_dense_vla` for the errors); ``kwargs`` go to ``__init__``."""
        return cls(load_dense_vla(path), device=device, **kwargs)
