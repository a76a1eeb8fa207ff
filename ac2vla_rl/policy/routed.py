"""The routed VLA as a TorchRL policy: the frozen dense teacher plus a router, per control step.

:class:`RoutedVLAPolicy` is a ``TensorDictModule`` over
:class:`~ac2vla_rl.models.routed.RoutedVLA`. It reads the observation, the action context of
:class:`~ac2vla_rl.transforms.ActionContextTransform` and (with cache reuse on) the cache state
of :class:`~ac2vla_rl.transforms.CognitionCacheTransform`; it writes the action, the gate and
route keys of ``DESIGN.md`` (including the step's counted FLOPs) and, like a recurrent policy,
the updated cache into ``("next", "cache", ...)``.

Router checkpoints (:meth:`RoutedVLAPolicy.save_router`) hold the router's config and weights
and a fingerprint of the teacher's config; they load with ``torch.load(weights_only=True)``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.models import DenseVLA, VLAConfig
    >>> from ac2vla_rl.policy import RoutedVLAPolicy
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2)
    >>> policy = RoutedVLAPolicy(DenseVLA(cfg), mode="tokens+layers", keep_ratio=0.4,
    ...                          num_layers_skipped=1, seed=0)
    >>> td = TensorDict({"pixels": torch.zeros(3, 84, 84, dtype=torch.uint8),
    ...     "proprio": torch.zeros(9), "task_id": torch.tensor([0]),
    ...     "prev_action": torch.zeros(7), "action_delta": torch.zeros(7),
    ...     "step_count": torch.zeros(1, dtype=torch.long)}, [])
    >>> out = policy(td)
    >>> out["route", "token_mask"].sum().item(), out["route", "layer_mask"].sum().item()
    (40, 2)
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ac2vla_rl.models.checkpoint import atomic_save, read_checkpoint
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.ensemble import AdaptiveEnsembler
from ac2vla_rl.models.routed import CacheState, RoutedVLA
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig
from ac2vla_rl.models.vla import DenseVLA
from ac2vla_rl.policy.dense import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    GATE_KEYS,
    ROUTE_KEYS,
    dense_vla_from_dict,
    ensembled_action,
    flatten_observation,
)

__all__ = [
    "CACHE_ENTRIES",
    "CONTEXT_KEYS",
    "ROUTER_FORMAT",
    "ROUTER_VERSION",
    "RoutedVLAPolicy",
    "add_vision_pool_stats",
    "config_fingerprint",
    "load_router",
]

ROUTER_FORMAT = "ac2vla_rl.router"
ROUTER_VERSION = 1
#: the action-context keys the router reads (ActionContextTransform + StepCounter)
CONTEXT_KEYS = ("prev_action", "action_delta", "step_count")
#: the cache entries under ``"cache"`` (CognitionCacheTransform)
CACHE_ENTRIES = ("z", "key", "valid", "age", "hits", "requests")


def config_fingerprint(config: VLAConfig) -> str:
    """SHA-256 (16 hex digits) of the teacher's config: a router is bound to its teacher."""
    blob = json.dumps(config.to_dict(), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def load_router(
    path: str | os.PathLike, teacher_config: VLAConfig
) -> tuple[ActionPriorRouter, dict[str, Any]]:
    """Load a router checkpoint for a teacher of ``teacher_config``; returns it and its metadata.

    Raises:
        FileNotFoundError: no file. ValueError: corrupt file, wrong format, a router trained
            for another teacher config, or weights that do not fit.
    """
    data = read_checkpoint(path, ROUTER_FORMAT, ROUTER_VERSION, ("config", "state_dict", "teacher"))
    if data["teacher"] != config_fingerprint(teacher_config):
        raise ValueError(
            f"{str(path)!r} is a router for another teacher (config fingerprint "
            f"{data['teacher']}, this teacher's is {config_fingerprint(teacher_config)})"
        )
    router = ActionPriorRouter(teacher_config, RouterConfig.from_dict(dict(data["config"])))
    try:
        router.load_state_dict(data["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"{str(path)!r}: router weights do not fit its config: {err}") from err
    return router, dict(data.get("metadata", {}))  # "hash": the vision hash's calibration


def add_vision_pool_stats(
    path: str | os.PathLike, pixels: torch.Tensor, *, batch_size: int = 256
) -> dict[str, torch.Tensor]:
    """Store the mean/std of ``v_bar`` over ``pixels`` (typical frames, e.g. a sample of the
    demos) in a dense checkpoint's metadata as ``vision_pool_stats``, atomically. Routed
    policies built from that checkpoint calibrate their cache hash with it."""
    from ac2vla_rl.models.cache import vision_pool_stats

    data = read_checkpoint(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
    model = dense_vla_from_dict(data, path)
    mean, std = vision_pool_stats(model.encode_vision, pixels, batch_size)
    stats = {"mean": mean, "std": std, "frames": int(pixels.shape[0])}
    data["metadata"] = {**dict(data.get("metadata", {})), "vision_pool_stats": stats}
    atomic_save(data, path)
    return stats


class RoutedVLAPolicy(TensorDictModuleBase):
    """Routed VLA policy (Algorithm 1 per step) over a frozen dense teacher.

    Args:
        teacher: the dense :class:`~ac2vla_rl.models.DenseVLA` (frozen).
        router: an :class:`~ac2vla_rl.models.router.ActionPriorRouter` (a new, untrained one
            when None, for the router methods).

    Keyword Args:
        mode: ``"dense"`` (router off: the teacher's computation), ``"routed"`` (cache reuse,
            token pruning and layer skipping), ``"cache"``, ``"tokens"``, ``"layers"``, or a
            ``"+"``-joined combination.
        method: ``"ac2"`` (default), ``"visual-only"``, ``"fastv-style"``,
            ``"visual-similarity-cache"`` or ``"static-layer-drop"``
            (:data:`~ac2vla_rl.models.routed.METHODS`).
        keep_ratio: vision tokens kept (0.4: the paper's max pruning 0.6).
        tau_cache: reuse request threshold (0.2; 1.0 disables reuse).
        max_layers_skipped: cap on skipped layers per step (None: no cap).
        num_layers_skipped: force exactly this many skipped (budget for an untrained router).
        layer_threshold: ``BinGate`` threshold.
        cache_slots: ``K``, must match the env's ``CognitionCacheTransform(slots=K)``.
        seed: the DDIM noise generator's seed (as :class:`~ac2vla_rl.policy.DenseVLAPolicy`).
        device: where the model runs; outputs go back to the input's device.
        ddim_steps: DDIM steps (the teacher's config when None).
        ensemble: CogACT adaptive ensembling of overlapping chunks per env, as
            :class:`~ac2vla_rl.policy.DenseVLAPolicy` (``action`` is then the ensembled one;
            ``action_chunk`` stays this step's chunk).
        ensemble_alpha: the ensembling temperature.
        **kwargs: further :class:`~ac2vla_rl.models.routed.RoutedVLA` options
            (``fastv_layer``, ``static_drop``, ``similarity_bits``, ``router_config``).

    Keys: in ``pixels`` ``[*B, 3, H, W]`` uint8, ``proprio`` ``[*B, P]``, ``task_id``
    ``[*B, 1]``, and (except in ``"dense"`` mode) ``prev_action`` ``[*B, A]``, ``action_delta``
    ``[*B, A]``, ``step_count`` ``[*B, 1]`` and, with cache reuse, ``("cache", ...)``; out
    ``action`` ``[*B, A]``, ``action_chunk`` ``[*B, H+1, A]``, ``("gates", "cache")`` ``[*B, 1]``,
    ``("gates", "tokens")`` ``[*B, N_v]``, ``("gates", "layers")`` ``[*B, L]``, ``("route",
    "cache_request")``/``("route", "cache_hit")`` bool ``[*B, 1]``, ``("route", "token_mask")``
    bool ``[*B, N_v]``, ``("route", "layer_mask")`` bool ``[*B, L]`` (all False on a cache hit:
    nothing ran), ``("route", "flops")`` ``[*B, 1]``, and ``("next", "cache", ...)``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv, Compose
        >>> from ac2vla_rl.models import DenseVLA, VLAConfig
        >>> from ac2vla_rl.policy import RoutedVLAPolicy
        >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2)
        >>> policy = RoutedVLAPolicy(DenseVLA(cfg), mode="routed", seed=0)
        >>> policy.cache_transform().slots, policy.cache_transform().feature_dim
        (4, 32)
    """

    def __init__(
        self,
        teacher: DenseVLA,
        router: ActionPriorRouter | None = None,
        *,
        mode: str | Sequence[str] = "routed",
        method: str = "ac2",
        keep_ratio: float | int = 0.4,
        tau_cache: float = 0.2,
        max_layers_skipped: int | None = None,
        num_layers_skipped: int | None = None,
        layer_threshold: float = 0.5,
        cache_slots: int = 4,
        seed: int | None = None,
        device: torch.device | str | None = None,
        ddim_steps: int | None = None,
        ensemble: bool = False,
        ensemble_alpha: float = 0.1,
        **kwargs: Any,
    ):
        super().__init__()
        self.model = RoutedVLA(
            teacher,
            router,
            method=method,
            axes=mode,
            keep_ratio=keep_ratio,
            tau_cache=tau_cache,
            layer_threshold=layer_threshold,
            max_layers_skipped=max_layers_skipped,
            num_layers_skipped=num_layers_skipped,
            cache_slots=cache_slots,
            **kwargs,
        )
        if device is not None:
            self.model.to(device)
        self.mode = mode
        self.ddim_steps = ddim_steps
        self.ensembler = (
            AdaptiveEnsembler(teacher.config.chunk_len, ensemble_alpha) if ensemble else None
        )
        self.generator: torch.Generator | None = None
        self.reset_noise(seed)
        self.in_keys = ["pixels", "proprio", "task_id"]
        if self.model.axes:
            self.in_keys += list(CONTEXT_KEYS)
        if "cache" in self.model.axes:
            self.in_keys += [("cache", k) for k in CACHE_ENTRIES]
        self.out_keys = ["action", "action_chunk", *GATE_KEYS, *ROUTE_KEYS]
        if "cache" in self.model.axes:
            self.out_keys += [("next", "cache", k) for k in CACHE_ENTRIES]
        self.eval()

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_checkpoint(
        cls,
        teacher_path: str | os.PathLike,
        router_path: str | os.PathLike | None = None,
        *,
        mode: str | Sequence[str] = "routed",
        device: torch.device | str | None = None,
        **kwargs: Any,
    ) -> RoutedVLAPolicy:
        """The teacher from ``teacher_path`` and the router from ``router_path`` (an untrained
        router when None); ``kwargs`` go to ``__init__`` (``keep_ratio``, ``tau_cache``, ...).

        Examples:
            >>> import ac2vla_rl
            >>> from ac2vla_rl.policy import RoutedVLAPolicy
            >>> p = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, mode="tokens")
            >>> p.model.axes == {"tokens"}
            True
        """
        data = read_checkpoint(teacher_path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
        teacher = dense_vla_from_dict(data, teacher_path)
        router, hash_stats = None, None
        if router_path is not None:
            router, meta = load_router(router_path, teacher.config)
            hash_stats = meta.get("hash")
            if not router.config.action_context and kwargs.get("method", "ac2") == "ac2":
                kwargs["method"] = "visual-only"
        policy = cls(teacher, router, mode=mode, device=device, **kwargs)
        if hash_stats is None:
            hash_stats = dict(data.get("metadata", {})).get("vision_pool_stats")
        if hash_stats is not None:
            policy.model.calibrate_hash(mean=hash_stats["mean"], std=hash_stats["std"])
        elif "cache" in policy.model.axes:
            warnings.warn(
                f"{str(teacher_path)!r} has no vision_pool_stats: the cache key's vision hash "
                "is uncalibrated and hashes different scenes alike; call "
                "policy.model.calibrate_hash(pixels) with typical frames",
                stacklevel=2,
            )
        return policy

    def save_router(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> None:
        """Write the router checkpoint atomically (config, weights, teacher fingerprint)."""
        router = self.model.router
        if router is None:
            raise ValueError(f"method {self.model.method!r} has no router to save")
        atomic_save(
            {
                "format": ROUTER_FORMAT,
                "version": ROUTER_VERSION,
                "config": router.config.to_dict(),
                "state_dict": {k: v.detach().cpu() for k, v in router.state_dict().items()},
                "teacher": config_fingerprint(self.config),
                "metadata": {
                    **dict(metadata or {}),
                    "hash": {
                        "mean": self.model.hash_center.detach().cpu().clone(),
                        "std": self.model.hash_scale.detach().cpu().clone(),
                    },
                },
            },
            path,
        )

    def cache_transform(self):
        """A :class:`~ac2vla_rl.transforms.CognitionCacheTransform` matching this policy."""
        from ac2vla_rl.transforms import CognitionCacheTransform

        return CognitionCacheTransform(
            slots=self.model.cache_slots, feature_dim=self.config.d_model
        )

    @property
    def needs_cache(self) -> bool:
        """True when cache reuse is on: the env must carry :meth:`cache_transform`'s state."""
        return "cache" in self.model.axes

    @property
    def config(self) -> VLAConfig:
        """The teacher's configuration."""
        return self.model.config

    @property
    def device(self) -> torch.device:
        """The device the model runs on."""
        return self.model.teacher.cognition.device

    def reset_noise(self, seed: int | None) -> None:
        """Reseed the policy's noise generator (``None``: use the global RNG)."""
        self.generator = (
            None if seed is None else torch.Generator(device=self.device).manual_seed(int(seed))
        )

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        if self.generator is not None and self.generator.device != self.device:
            self.generator = torch.Generator(device=self.device).manual_seed(
                self.generator.initial_seed()
            )
        return out

    # -- one step -------------------------------------------------------------------------
    def _get(self, td: TensorDictBase, key, shape, hint: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"RoutedVLAPolicy(mode={self.mode!r}) needs {key!r} in its input: {hint}"
            )
        return value.reshape(-1, *shape).to(self.device)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        dev = self.device
        px, proprio, task_id, lead, out_device = flatten_observation(tensordict, cfg, dev)
        b = px.shape[0]
        hint = "wrap the env with ActionContextTransform.with_step_counter(env)"
        if self.model.axes:
            prev = self._get(tensordict, "prev_action", (cfg.action_dim,), hint)
            delta = self._get(tensordict, "action_delta", (cfg.action_dim,), hint)
            step = self._get(tensordict, "step_count", (1,), hint)
        else:
            prev = delta = torch.zeros(b, cfg.action_dim, device=dev)
            step = torch.zeros(b, 1, device=dev)
        cache = None
        if "cache" in self.model.axes:
            chint = (
                f"add CognitionCacheTransform(slots={self.model.cache_slots}, "
                f"feature_dim={cfg.d_model}) to the env (policy.cache_transform())"
            )
            k, d = self.model.cache_slots, cfg.d_model
            shapes = {"z": (k, d), "key": (k, 2), "valid": (k,), "age": (k,)}
            shapes.update(hits=(1,), requests=(1,))
            cache = CacheState(
                *(self._get(tensordict, ("cache", n), shapes[n], chint) for n in CACHE_ENTRIES)
            )
        out = self.model.step(
            px,
            proprio,
            task_id,
            prev_action=prev,
            action_delta=delta,
            step_count=step,
            cache=cache,
            generator=self.generator,
            ddim_steps=self.ddim_steps,
        )
        action = out.chunk[:, 0]
        if self.ensembler is not None:
            action = ensembled_action(self.ensembler, tensordict, out.chunk)
        values = {
            "action": action.clamp(-1.0, 1.0),
            "action_chunk": out.chunk,
            ("gates", "cache"): out.p_cache,
            ("gates", "tokens"): out.token_scores,
            ("gates", "layers"): out.layer_probs,
            ("route", "cache_request"): out.request,
            ("route", "cache_hit"): out.hit,
            ("route", "token_mask"): out.token_mask,
            ("route", "layer_mask"): out.layer_mask,
            ("route", "flops"): out.flops,
        }
        if out.cache is not None:
            for name, value in zip(CACHE_ENTRIES, out.cache, strict=True):
                values[("next", "cache", name)] = value
        for key, value in values.items():
            tensordict.set(key, value.reshape(*lead, *value.shape[1:]).to(out_device))
        return tensordict
