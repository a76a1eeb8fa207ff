"""The routed VLA as a TorchRL policy: the frozen dense teacher plus a router, per control step.

:class:`RoutedVLAPolicy` is a ``TensorDictModule`` over
:class:`~ac2vla_rl.models.routed.RoutedVLA`. It reads the observation, the action context of
:class:`~ac2vla_rl.transforms.ActionContextTransform` and (with cache reuse on) the cache state
of :class:`~ac2vla_rl.transforms.CognitionCacheTransform`; it writes the action, the gate and
route keys of ``docs/design.md`` (including the step's counted FLOPs) and, like a recurrent policy,
the updated cache into ``("next", "cache", ...)``.

The routing options are one :class:`~ac2vla_rl.models.routing.RoutingConfig`. Router
checkpoints (:meth:`RoutedVLAPolicy.save_router`) hold the router's config and weights, the
routing options, the vision hash's calibration and a fingerprint of the teacher's config; they
load with ``torch.load(weights_only=True)``, and
:meth:`RoutedVLAPolicy.from_checkpoint` restores the saved routing options (explicit keyword
arguments override them).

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
    ...     "prev_action": torch.zeros(7), "action_delta_norm": torch.zeros(1),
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
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from ac2vla_rl.keys import CACHE, CONTEXT_KEYS, GATE_KEYS, ROUTE_KEYS
from ac2vla_rl.models.cache import CacheState, cache_layout, vision_pool_stats
from ac2vla_rl.models.checkpoint import load_checkpoint, save_checkpoint
from ac2vla_rl.models.config import VLAConfig
from ac2vla_rl.models.routed import RoutedStep, RoutedVLA
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.models.vla import DenseVLA
from ac2vla_rl.policy.base import VLAPolicyBase, flatten_observation
from ac2vla_rl.policy.dense import dense_vla_from_dict

__all__ = [
    "LEGACY_BINDINGS",
    "RoutedVLAPolicy",
    "add_vision_pool_stats",
    "config_fingerprint",
    "load_router",
    "resolve_router",
    "weights_digest",
]


def resolve_router(router: str | os.PathLike | None, teacher: str | os.PathLike) -> Path | None:
    """The router file a ``router`` argument names: ``"default"`` is
    :data:`ac2vla_rl.DEFAULT_ROUTER` when ``teacher`` is :data:`ac2vla_rl.DEFAULT_TEACHER` and
    the file exists (else no router); None or ``"none"`` is no router (an untrained one); any
    other value is a path.

    Examples:
        >>> import ac2vla_rl
        >>> from ac2vla_rl.policy.routed import resolve_router
        >>> resolve_router("none", ac2vla_rl.DEFAULT_TEACHER) is None
        True
        >>> resolve_router("default", "other_teacher.pt") is None
        True
    """
    if router is None or str(router).lower() == "none":
        return None
    if str(router) == "default":
        import ac2vla_rl

        same = Path(teacher).resolve() == ac2vla_rl.DEFAULT_TEACHER.resolve()
        return ac2vla_rl.DEFAULT_ROUTER if same and ac2vla_rl.DEFAULT_ROUTER.is_file() else None
    return Path(router)


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 (16 hex digits) of a model's weights and buffers (names, dtypes, shapes and
    bytes): a router is bound to the teacher weights it was distilled from.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.policy.routed import weights_digest
        >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
        >>> weights_digest(a) == weights_digest(a), weights_digest(a) == weights_digest(b)
        (True, False)
    """
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def _file_sha(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


#: routers saved before routers recorded their teacher's weights (the shipped ones), by the
#: SHA-256 of the file -> the weights digest of the teacher they were distilled from
LEGACY_BINDINGS: dict[str, str] = {
    "34dd4946348e2025": "dec112fde4fff3be",  # ac2vla_rl/checkpoints/router.pt
    "a1c03f0b914a7f10": "dec112fde4fff3be",  # ac2vla_rl/checkpoints/visual_only_router.pt
    "1b8d710c871c17fa": "dec112fde4fff3be",  # results/router_budget/router.pt
}


def config_fingerprint(config: VLAConfig) -> str:
    """SHA-256 (16 hex digits) of the teacher's config: a router is bound to its teacher."""
    blob = json.dumps(config.identity_dict(), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def load_router(
    path: str | os.PathLike, teacher_config: VLAConfig, teacher_weights: str | None = None
) -> tuple[ActionPriorRouter, dict[str, Any]]:
    """Load a router checkpoint for a teacher of ``teacher_config`` (and, when given, weights
    digest ``teacher_weights``, :func:`weights_digest`); returns it and its metadata
    (``"hash"``: the vision hash's calibration; ``"routing"``: the saved
    :class:`~ac2vla_rl.models.routing.RoutingConfig` as a dict, when saved).

    Raises:
        FileNotFoundError: no file. ValueError: corrupt file, wrong format, a router trained
            for another teacher config or distilled from other teacher weights (the digest
            the router recorded, or :data:`LEGACY_BINDINGS` for a shipped router saved before
            routers recorded it), or weights that do not fit.
    """
    data = load_checkpoint(path, "router")
    if data["teacher"] != config_fingerprint(teacher_config):
        raise ValueError(
            f"{str(path)!r} is a router for another teacher (config fingerprint "
            f"{data['teacher']}, this teacher's is {config_fingerprint(teacher_config)})"
        )
    bound = dict(data.get("metadata", {})).get("teacher_weights")
    bound = bound or LEGACY_BINDINGS.get(_file_sha(path))
    if teacher_weights is not None and bound is not None and bound != teacher_weights:
        raise ValueError(
            f"{str(path)!r} was distilled from another teacher (weights digest {bound}; this "
            f"teacher's is {teacher_weights}): a router is bound to the weights it was "
            "distilled from. Distil one for this teacher (python train/distill.py --teacher "
            "...), or pass router_path='none' (--router none) for an untrained router"
        )
    router = ActionPriorRouter(teacher_config, RouterConfig.from_dict(dict(data["config"])))
    try:
        router.load_state_dict(data["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"{str(path)!r}: router weights do not fit its config: {err}") from err
    meta = dict(data.get("metadata", {}))
    if "routing" in data:
        meta["routing"] = dict(data["routing"])
    return router, meta


def add_vision_pool_stats(
    path: str | os.PathLike, pixels: torch.Tensor, *, batch_size: int = 256
) -> dict[str, torch.Tensor]:
    """Store the mean/std of ``v_bar`` over ``pixels`` (typical frames, e.g. a sample of the
    demos) in a dense checkpoint's metadata as ``vision_pool_stats``, atomically. Routed
    policies built from that checkpoint calibrate their cache hash with it."""
    data = load_checkpoint(path, "teacher")
    model = dense_vla_from_dict(data, path)
    mean, std = vision_pool_stats(model.encode_vision, pixels, batch_size)
    stats = {"mean": mean, "std": std, "frames": int(pixels.shape[0])}
    metadata = {**dict(data.get("metadata", {})), "vision_pool_stats": stats}
    save_checkpoint(
        path, "teacher", config=data["config"], state_dict=data["state_dict"], metadata=metadata
    )
    return stats


class RoutedVLAPolicy(VLAPolicyBase):
    """Routed VLA policy (Algorithm 1 per step) over a frozen dense teacher.

    Args:
        teacher: the dense :class:`~ac2vla_rl.models.DenseVLA` (frozen).
        router: an :class:`~ac2vla_rl.models.router.ActionPriorRouter` (a new, untrained one
            when None, for the router methods).
        routing: the routing options (:class:`~ac2vla_rl.models.routing.RoutingConfig`: method,
            mode, keep ratio, tau_cache, layer budget, cache slots, the baselines' knobs); its
            defaults when None.

    Keyword Args:
        seed: the DDIM noise generator's seed (as :class:`~ac2vla_rl.policy.DenseVLAPolicy`).
        device: where the model runs; outputs go back to the input's device.
        ddim_steps: DDIM steps (the teacher's config when None).
        ensemble: CogACT adaptive ensembling of overlapping chunks per env, as
            :class:`~ac2vla_rl.policy.DenseVLAPolicy` (``action`` is then the ensembled one;
            ``action_chunk`` stays this step's chunk).
        ensemble_alpha: the ensembling temperature.
        compile: run through compiled graphs, as :class:`~ac2vla_rl.policy.DenseVLAPolicy`
            (the teacher's stages; the routed step's orchestration stays eager).
        compile_mode: the ``torch.compile`` mode (None: CUDA graphs on CUDA).
        router_config: the :class:`~ac2vla_rl.models.router.RouterConfig` of a new router.
        **overrides: :class:`~ac2vla_rl.models.routing.RoutingConfig` fields replacing
            ``routing``'s: ``mode`` (``"dense"``, ``"routed"``, ``"cache"``, ``"tokens"``,
            ``"layers"`` or a ``"+"``-joined combination), ``method`` (``"ac2"``,
            ``"visual-only"``, ``"fastv-style"``, ``"visual-similarity-cache"``,
            ``"static-layer-drop"``), ``keep_ratio`` (0.4), ``tau_cache`` (0.2; 1.0 disables
            reuse), ``num_layers_skipped``, ``max_layers_skipped``, ``layer_threshold``,
            ``cache_slots`` (must match the env's ``CognitionCacheTransform(slots=K)``), ...

    Keys: in ``pixels`` ``[*B, 3, H, W]`` uint8, ``proprio`` ``[*B, P]``, ``task_id``
    ``[*B, 1]``, and (except in ``"dense"`` mode) ``prev_action`` ``[*B, A]``,
    ``action_delta_norm`` ``[*B, 1]``, ``step_count`` ``[*B, 1]`` and, with cache reuse,
    ``("cache", ...)``; out ``action`` ``[*B, A]``, ``action_chunk`` ``[*B, H+1, A]``,
    ``("gates", "cache")`` ``[*B, 1]``, ``("gates", "tokens")`` ``[*B, N_v]``, ``("gates",
    "layers")`` ``[*B, L]``, ``("route", "cache_request")``/``("route", "cache_hit")`` bool
    ``[*B, 1]``, ``("route", "token_mask")`` bool ``[*B, N_v]``, ``("route", "layer_mask")``
    bool ``[*B, L]`` (all False on a cache hit: nothing ran), ``("route", "flops")`` ``[*B, 1]``,
    ``("gates", "full")`` ``[*B, 1]`` (the token budget gate's ``p_full``, only with a router
    that has it) and ``("next", "cache", ...)``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import DenseVLA, VLAConfig
        >>> from ac2vla_rl.policy import RoutedVLAPolicy
        >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3, head_width=32, head_heads=2)
        >>> policy = RoutedVLAPolicy(DenseVLA(cfg), mode="routed", seed=0)
        >>> policy.cache_transform().slots, policy.cache_transform().feature_dim
        (4, 32)
        >>> policy.routing.keep_ratio, policy.routing.tau_cache
        (0.4, 0.2)
    """

    def __init__(
        self,
        teacher: DenseVLA,
        router: ActionPriorRouter | None = None,
        routing: RoutingConfig | None = None,
        *,
        seed: int | None = None,
        device: torch.device | str | None = None,
        ddim_steps: int | None = None,
        ensemble: bool = False,
        ensemble_alpha: float = 0.1,
        compile: bool = False,
        compile_mode: str | None = None,
        router_config: RouterConfig | None = None,
        **overrides: Any,
    ):
        super().__init__()
        self.model = RoutedVLA(teacher, router, routing, router_config=router_config, **overrides)
        self.setup(
            seed=seed,
            ddim_steps=ddim_steps,
            ensemble=ensemble,
            ensemble_alpha=ensemble_alpha,
            device=device,
            compile=compile,
            compile_mode=compile_mode,
        )
        self.in_keys = ["pixels", "proprio", "task_id"]
        if self.model.axes:
            self.in_keys += list(CONTEXT_KEYS)
        self._cache_layout = cache_layout(
            self.model.cache_slots, self.config.d_model, self.config.chunk_shape
        )
        if self.needs_cache:
            self.in_keys += [(CACHE, k) for k in self._cache_layout]
        self.out_keys = ["action", "action_chunk", *GATE_KEYS, *ROUTE_KEYS]
        if self.needs_cache:
            self.out_keys += [("next", CACHE, k) for k in self._cache_layout]
        self.eval()

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_checkpoint(
        cls,
        teacher_path: str | os.PathLike,
        router_path: str | os.PathLike | None = "default",
        routing: RoutingConfig | None = None,
        *,
        device: torch.device | str | None = None,
        **kwargs: Any,
    ) -> RoutedVLAPolicy:
        """The teacher from ``teacher_path`` and the router from ``router_path`` (an untrained
        router when None or ``"none"``; ``"default"``, the default, is the shipped router for
        the shipped teacher and an untrained one otherwise: :func:`resolve_router`).

        The routing options are the router checkpoint's (defaults without one), replaced by
        ``routing`` when given, then by the :class:`~ac2vla_rl.models.routing.RoutingConfig`
        fields among ``kwargs`` (``mode=``, ``keep_ratio=``, ...); the other ``kwargs`` go to
        ``__init__`` (``seed``, ``ensemble``, ...).

        Examples:
            >>> import ac2vla_rl
            >>> from ac2vla_rl.policy import RoutedVLAPolicy
            >>> p = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, mode="tokens")
            >>> p.model.axes == {"tokens"}
            True
        """
        data = load_checkpoint(teacher_path, "teacher")
        teacher = dense_vla_from_dict(data, teacher_path)
        router, hash_stats, saved = None, None, None
        asked_default = router_path is not None and str(router_path) == "default"
        router_path = resolve_router(router_path, teacher_path)
        if router_path is not None:
            router, meta = load_router(router_path, teacher.config, weights_digest(teacher))
            hash_stats = meta.get("hash")
            if "routing" in meta:
                saved = RoutingConfig.from_dict(meta["routing"])
            elif not router.config.action_context:
                saved = RoutingConfig(method="visual-only")
        if routing is None:
            routing = saved or RoutingConfig()
        policy = cls(teacher, router, routing, device=device, **kwargs)
        if router_path is None and asked_default and policy.model.router is not None:
            warnings.warn(
                f"{str(teacher_path)!r} is not the shipped teacher, so the default router "
                "(distilled for the shipped teacher) is not used and the router is untrained; "
                "pass router_path (--router) to use a distilled one, or 'none' to silence this",
                stacklevel=2,
            )
        if hash_stats is None:
            hash_stats = dict(data.get("metadata", {})).get("vision_pool_stats")
        if hash_stats is not None:
            policy.model.calibrate_hash(mean=hash_stats["mean"], std=hash_stats["std"])
        elif policy.needs_cache:
            warnings.warn(
                f"{str(teacher_path)!r} has no vision_pool_stats: the cache key's vision hash "
                "is uncalibrated and hashes different scenes alike; call "
                "policy.model.calibrate_hash(pixels) with typical frames",
                stacklevel=2,
            )
        return policy

    def save_router(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> None:
        """Write the router checkpoint atomically: the router's config and weights, the routing
        options, the vision hash's calibration and the teacher's config fingerprint."""
        router = self.model.router
        if router is None:
            raise ValueError(f"method {self.model.method!r} has no router to save")
        hash_stats = {
            "mean": self.model.hash_center.detach().cpu().clone(),
            "std": self.model.hash_scale.detach().cpu().clone(),
        }
        save_checkpoint(
            path,
            "router",
            config=router.config.to_dict(),
            state_dict=router.state_dict(),
            metadata={
                **dict(metadata or {}),
                "hash": hash_stats,
                "teacher_weights": weights_digest(self.vla),
            },
            teacher=config_fingerprint(self.config),
            routing=self.routing.to_dict(),
        )

    def cache_transform(self):
        """A :class:`~ac2vla_rl.transforms.CognitionCacheTransform` matching this policy."""
        from ac2vla_rl.transforms import CognitionCacheTransform

        return CognitionCacheTransform(
            slots=self.model.cache_slots,
            feature_dim=self.config.d_model,
            chunk_shape=self.config.chunk_shape,
        )

    @property
    def routing(self) -> RoutingConfig:
        """The routing options."""
        return self.model.routing

    @property
    def mode(self) -> str:
        """The axes on (``routing.mode``)."""
        return self.model.routing.mode

    @property
    def needs_cache(self) -> bool:
        """True when cache reuse is on: the env must carry :meth:`cache_transform`'s state."""
        return "cache" in self.model.axes

    @property
    def vla(self) -> DenseVLA:
        """The frozen teacher."""
        return self.model.teacher

    # -- one step -------------------------------------------------------------------------
    def _get(self, td: TensorDictBase, key, shape, hint: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"RoutedVLAPolicy(mode={self.mode!r}) needs {key!r} in its input: {hint}"
            )
        return value.reshape(-1, *shape).to(self.device)

    def _read_cache(self, tensordict: TensorDictBase) -> CacheState:
        hint = (
            f"add CognitionCacheTransform(slots={self.model.cache_slots}, "
            f"feature_dim={self.config.d_model}, chunk_shape={self.config.chunk_shape}) to the env "
            "(policy.cache_transform())"
        )
        return CacheState(
            *(
                self._get(tensordict, (CACHE, name), shape, hint)
                for name, (shape, _) in self._cache_layout.items()
            )
        )

    @torch.no_grad()
    def routed_step(
        self, tensordict: TensorDictBase
    ) -> tuple[RoutedStep, torch.Size, torch.device]:
        """Algorithm 1 on the tensordict's observations, context and cache: the
        :class:`~ac2vla_rl.models.routed.RoutedStep` (flat batch), the input's batch shape and
        device (:meth:`forward` writes it with :meth:`write_step`)."""
        cfg = self.config
        dev = self.device
        px, proprio, task_id, lead, out_device = flatten_observation(tensordict, cfg, dev)
        b = px.shape[0]
        hint = "wrap the env with ActionContextTransform.with_step_counter(env)"
        if self.model.axes:
            prev, norm, step = (
                self._get(tensordict, key, shape, hint)
                for key, shape in zip(CONTEXT_KEYS, ((cfg.action_dim,), (1,), (1,)), strict=True)
            )
        else:
            prev = torch.zeros(b, cfg.action_dim, device=dev)
            norm = step = torch.zeros(b, 1, device=dev)
        out = self.model.step(
            px,
            proprio,
            task_id,
            prev_action=prev,
            delta_norm=norm,
            step_count=step,
            cache=self._read_cache(tensordict) if self.needs_cache else None,
            generator=self.generator,
            ddim_steps=self.ddim_steps,
        )
        return out, lead, out_device

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out, lead, out_device = self.routed_step(tensordict)
        return self.write_step(tensordict, out, lead, out_device)
