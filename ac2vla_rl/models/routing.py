"""The routing options: one :class:`RoutingConfig` from the command line to the router checkpoint.

A routed policy is the frozen teacher, a router (for the router methods) and these options: which
method decides the gates, which of the three axes are on, and each axis's budget. The same
dataclass is embedded in the scripts' options (``train/evaluate.py``, ``train/distill.py``,
``python -m ac2vla_rl.viz record``), held by :class:`~ac2vla_rl.models.routed.RoutedVLA`, and
saved in router checkpoints, so a router loads back with the options it was trained and
evaluated with; explicit keyword arguments override the saved values.

Examples:
    >>> from ac2vla_rl.models.routing import RoutingConfig, parse_axes
    >>> cfg = RoutingConfig(keep_ratio=0.3, tau_cache=0.5, method="visual-only")
    >>> RoutingConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> cfg.replace(keep_ratio=0.6).keep_ratio, sorted(cfg.axes)
    (0.6, ['cache', 'layers', 'tokens'])
    >>> sorted(parse_axes("tokens+layers"))
    ['layers', 'tokens']
    >>> RoutingConfig(keep_count=25).keep, RoutingConfig(keep_ratio=1.0).keep  # 25 tokens; all
    (25, 1.0)
    >>> sorted(RoutingConfig(method="fastv-style").axes)  # "routed": every axis it has
    ['tokens']
    >>> RoutingConfig(method="static-layer-drop", mode="tokens")
    Traceback (most recent call last):
    ...
    ValueError: method 'static-layer-drop' has no tokens axis (mode='tokens'); its axes: layers (mode='routed' turns on every axis a method has, 'dense' none)
    >>> RoutingConfig(method="fastv")
    Traceback (most recent call last):
    ...
    ValueError: unknown method 'fastv'; accepted: ac2, chunk-stride, fastv-style, static-layer-drop, visual-only, visual-similarity-cache
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from ac2vla_rl.models.config import dataclass_from_dict

__all__ = ["AXES", "HIT_CHUNKS", "METHODS", "REUSE_RULES", "RoutingConfig", "parse_axes"]

#: the three ways of saving compute
AXES = ("cache", "tokens", "layers")
#: routing methods and the axes each can decide
METHODS: dict[str, tuple[str, ...]] = {
    "ac2": AXES,
    "visual-only": AXES,
    "fastv-style": ("tokens",),
    "visual-similarity-cache": ("cache",),
    "static-layer-drop": ("layers",),
    "chunk-stride": ("cache",),
}
#: how kept vision tokens weigh in attention (RoutingConfig.token_weighting)
TOKEN_WEIGHTINGS = ("none", "cells")
#: a cache hit's action chunk (``RoutingConfig.hit_chunk``)
HIT_CHUNKS = ("decode", "shift", "stored")
#: what a cache hit reuses (``RoutingConfig.reuse``)
REUSE_RULES = ("key", "latest")
#: the methods whose gates come from a learned router
ROUTER_METHODS = ("ac2", "visual-only")


def parse_axes(mode: str | Sequence[str]) -> frozenset[str]:
    """``"dense"`` (none), ``"routed"`` (all three), an axis name, ``"tokens+layers"``, or a list."""
    if isinstance(mode, str):
        if mode == "dense":
            return frozenset()
        if mode == "routed":
            return frozenset(AXES)
        parts = mode.split("+")
    else:
        parts = list(mode)
    bad = [p for p in parts if p not in AXES]
    if bad:
        raise ValueError(
            f"unknown mode {mode!r}: use 'dense', 'routed', one of {AXES} or a '+'-joined "
            f"combination such as 'tokens+layers'"
        )
    return frozenset(parts)


@dataclass
class RoutingConfig:
    """How a routed policy saves compute: the method, the axes and their budgets.

    Checks that need the teacher (``num_layers_skipped``, ``fastv_layer`` and ``static_drop``
    against its depth) run when :class:`~ac2vla_rl.models.routed.RoutedVLA` is built.
    """

    #: who decides the gates: "ac2" (the action-prior router), "visual-only" (the router without
    #: its action-context inputs), "fastv-style", "visual-similarity-cache", "static-layer-drop",
    #: "chunk-stride" (the dense teacher plans every ``stride`` steps, its chunk runs open loop
    #: in between: :mod:`ac2vla_rl.models.chunk_stride`)
    method: str = field(
        default="ac2",
        metadata={
            "help": "routing method: ac2, visual-only, fastv-style, visual-similarity-cache, "
            "static-layer-drop, chunk-stride"
        },
    )
    #: the axes on: "routed" (every axis the method has: cache, tokens and layers for ac2 and
    #: visual-only), "dense" (none), one axis, or "a+b". A named axis the method does not have
    #: (:data:`METHODS`) is refused
    mode: str = field(
        default="routed",
        metadata={
            "help": "axes on: routed (every axis the method has), dense, cache, tokens, layers, "
            "or a+b"
        },
    )
    #: vision tokens kept when pruning, as a share of them in (0, 1] (1.0: all; 0.4: the
    #: paper's max pruning 0.6); always a float: a number of tokens is ``keep_count``
    keep_ratio: float = field(
        default=0.4, metadata={"help": "share of the vision tokens kept when pruning, in (0, 1]"}
    )
    #: vision tokens kept when pruning, as a number of tokens (>= 1; more than the teacher has
    #: keeps them all); replaces ``keep_ratio`` when set (None: ``keep_ratio`` decides).
    #: :attr:`keep` is what routing uses
    keep_count: int | None = field(
        default=None,
        metadata={
            "help": "number of vision tokens kept when pruning, >= 1 (none: --keep-ratio decides)"
        },
    )
    #: reuse request threshold: request when p_cache >= tau_cache (1.0 disables reuse)
    tau_cache: float = field(
        default=0.2, metadata={"help": "cache reuse request threshold (1.0 disables reuse)"}
    )
    #: how kept vision tokens weigh in attention: "none" (as in the dense sequence) or "cells"
    #: (each kept token counts for the dropped patches nearest to it: proportional attention,
    #: :func:`~ac2vla_rl.models.compaction.cell_sizes`)
    token_weighting: str = field(
        default="none",
        metadata={
            "help": "kept tokens' attention weight: none, or cells (each counts for the dropped "
            "patches nearest to it)"
        },
    )
    #: BinGate threshold on the layer execution probabilities
    layer_threshold: float = field(default=0.5, metadata={"help": "BinGate layer threshold"})
    #: cap on layers skipped per step (None: no cap)
    max_layers_skipped: int | None = field(
        default=None, metadata={"help": "cap on layers skipped per step (none: no cap)"}
    )
    #: skip exactly this many layers per step, the least probable (overrides the threshold; the
    #: static method's count)
    num_layers_skipped: int | None = field(
        default=None,
        metadata={"help": "force this many layers skipped per step (none: the gates decide)"},
    )
    #: a cached feature serves lookups for at most this many steps after it was computed (None:
    #: no limit, and a hit refreshes its entry's LRU age). With a limit, an entry's age counts
    #: the steps since its z was computed, hits do not refresh it, and the oldest entry is
    #: replaced first: a stale z is never reused past the limit
    cache_max_age: int | None = field(
        default=None,
        metadata={
            "help": "reuse a cached feature for at most this many steps after it was computed "
            "(none: no limit)"
        },
    )
    #: the action chunk of a cache hit. ``"decode"`` (the paper): the head decodes the cached
    #: z and the chunk runs from its index 0. The cached z saw an older frame, so its chunk
    #: starts at that older step: ``"shift"`` decodes the cached z and advances the chunk by its
    #: lag (the steps since that z was computed; the last action repeats at the end), and
    #: ``"stored"`` advances the chunk decoded when that z was computed, stored beside it in
    #: the cache, so the head does not run on a hit (action chunking's open-loop execution).
    #: ``"shift"`` and ``"stored"`` need a ``cache_max_age`` (the lag is known only when hits
    #: do not refresh an entry's age)
    hit_chunk: str = field(
        default="decode",
        metadata={
            "help": "a cache hit's action chunk: decode (the head on the cached z), shift (the "
            "same, advanced by the steps since that z was computed) or stored (the chunk "
            "decoded with that z, advanced; the head does not run)"
        },
    )
    #: what a reuse request finds. ``"key"`` (the paper): a cached entry whose key
    #: ``(Quant(||Delta a||), Hash(v_bar))`` equals this step's, so the hash decides whether a
    #: request hits. ``"latest"``: the last plan, whatever its key, while it is younger than
    #: ``cache_max_age`` (at most the chunk length), so the reuse gate alone decides between
    #: executing the stored chunk (``hit_chunk="stored"``) and re-planning; every plan is
    #: stored, and the router's cue tells it the plan's age and how far the scene moved since
    #: (``RouterConfig.plan_cue``)
    reuse: str = field(
        default="key",
        metadata={
            "help": "what a reuse request finds: key (an entry with this step's cache key) or "
            "latest (the last plan while younger than --cache-max-age; the gate decides)"
        },
    )
    #: the token axis prunes after this many backbone layers: they run on every vision token
    #: (and the layer gates still apply to them), then Compact and RoPEAlign keep the chosen
    #: tokens' hidden states for the remaining layers (0: the paper's pruning before the
    #: backbone). The kept tokens have then attended to the pruned ones once
    prune_after: int = field(
        default=0,
        metadata={"help": "backbone layers that run on all vision tokens before the pruning"},
    )
    #: the token budget gate (an addition to the paper; needs a router built with
    #: ``RouterConfig(budget_gate=True)``): a step that runs the backbone keeps every vision
    #: token when the router's ``p_full >= tau_full``, and ``keep_ratio`` of them otherwise
    #: (:func:`~ac2vla_rl.models.router.token_budget_gate`). 1.0: never (the paper's fixed
    #: ratio), so ``keep_ratio`` is the least share a step keeps
    tau_full: float = field(
        default=1.0,
        metadata={
            "help": "token budget gate: a missed step keeps every vision token when the "
            "router's p_full >= tau_full (1.0: never)"
        },
    )
    #: cache slots K per env (the env's CognitionCacheTransform(slots=K))
    cache_slots: int = field(default=4, metadata={"help": "cognition-cache slots per env"})
    #: fastv-style: full layers before ranking the vision tokens
    fastv_layer: int = field(default=2, metadata={"help": "fastv-style: full layers first"})
    #: static-layer-drop: the layers skipped (None: the num_layers_skipped (default L // 3)
    #: layers just below the last)
    static_drop: list[int] | None = field(
        default=None, metadata={"help": "static-layer-drop: layers skipped (none: default)"}
    )
    #: chunk-stride: the dense teacher plans on an episode's first step and every ``stride``
    #: steps after it; the steps in between execute its chunk (1: dense; at most the chunk's
    #: length, checked against the teacher)
    stride: int = field(
        default=8,
        metadata={
            "help": "chunk-stride: re-plan every this many steps (execute the chunk between)"
        },
    )
    #: visual-similarity-cache: sign bits of its vision-only hash
    similarity_bits: int = field(default=8, metadata={"help": "visual-similarity-cache: hash bits"})

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(
                f"unknown method {self.method!r}; accepted: {', '.join(sorted(METHODS))}"
            )
        asked = parse_axes(self.mode)
        if self.mode not in ("dense", "routed"):  # the named axes: each one the method's
            has = METHODS[self.method]
            missing = [a for a in AXES if a in asked and a not in has]
            if missing:
                raise ValueError(
                    f"method {self.method!r} has no {' or '.join(missing)} "
                    f"axis (mode={self.mode!r}); its axes: {', '.join(has)} (mode='routed' "
                    "turns on every axis a method has, 'dense' none)"
                )
        k = self.keep_ratio
        if isinstance(k, bool) or not isinstance(k, int | float):
            raise TypeError(
                f"keep_ratio must be a float share in (0, 1] (a number of tokens: keep_count), "
                f"got {k!r}"
            )
        if isinstance(k, int):
            message = (
                f"keep_ratio={k} is an int: keep_ratio is the share of the vision tokens kept, "
                f"a float in (0, 1] (keep_ratio=1.0 keeps all); for a number of tokens use "
                f"keep_count={k}"
            )
            if k <= 1:  # keep_ratio=1 (one token) against 1.0 (all): refused, not guessed
                raise ValueError(message)
            # an int count above 1 is unambiguous: still read as a count, and deprecated
            warnings.warn(message, FutureWarning, stacklevel=3)
        elif not 0.0 < k <= 1.0:
            raise ValueError(f"keep_ratio must be a ratio in (0, 1] or an int count, got {k}")
        c = self.keep_count
        if c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1):
            raise ValueError(
                f"keep_count must be an int number of tokens >= 1 or None (a share: "
                f"keep_ratio), got {c!r}"
            )
        if self.token_weighting not in TOKEN_WEIGHTINGS:
            raise ValueError(
                f"unknown token_weighting {self.token_weighting!r}; accepted: "
                f"{', '.join(TOKEN_WEIGHTINGS)}"
            )
        self._check_cache()
        if not 0.0 <= self.layer_threshold <= 1.0:
            raise ValueError(f"layer_threshold must be in [0, 1], got {self.layer_threshold}")
        for name in ("max_layers_skipped", "num_layers_skipped"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"{name} must be >= 0 or None, got {value}")
        if not 0.0 <= self.tau_full <= 1.0:
            raise ValueError(f"tau_full must be in [0, 1] (1.0: never), got {self.tau_full}")
        if self.prune_after < 0:
            raise ValueError(f"prune_after must be >= 0, got {self.prune_after}")
        if self.fastv_layer < 0:
            raise ValueError(f"fastv_layer must be >= 0, got {self.fastv_layer}")
        if isinstance(self.stride, bool) or not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(
                f"stride must be an int >= 1 (1: plan every step), got {self.stride!r}"
            )
        if not 1 <= self.similarity_bits <= 62:
            raise ValueError(f"similarity_bits must be in [1, 62], got {self.similarity_bits}")
        if self.static_drop is not None:
            self.static_drop = [int(i) for i in self.static_drop]

    def _check_cache(self) -> None:
        """The cache axis's options (part of ``__post_init__``)."""
        if not 0.0 <= self.tau_cache <= 1.0:
            raise ValueError(f"tau_cache must be in [0, 1], got {self.tau_cache}")
        if self.cache_max_age is not None and self.cache_max_age < 1:
            raise ValueError(f"cache_max_age must be >= 1 or None, got {self.cache_max_age}")
        if self.hit_chunk not in HIT_CHUNKS:
            raise ValueError(
                f"unknown hit_chunk {self.hit_chunk!r}; accepted: {', '.join(HIT_CHUNKS)}"
            )
        if self.reuse not in REUSE_RULES:
            raise ValueError(f"unknown reuse {self.reuse!r}; accepted: {', '.join(REUSE_RULES)}")
        if self.reuse == "latest" and (self.hit_chunk == "decode" or self.cache_max_age is None):
            raise ValueError(
                "reuse='latest' executes the last plan's chunk: it needs hit_chunk 'stored' (or "
                f"'shift') and a cache_max_age (below the chunk length), got hit_chunk="
                f"{self.hit_chunk!r}, cache_max_age={self.cache_max_age!r}"
            )
        if self.cache_slots < 1:
            raise ValueError(f"cache_slots must be >= 1, got {self.cache_slots}")

    @property
    def axes(self) -> frozenset[str]:
        """The axes that are on and that the method can decide."""
        return parse_axes(self.mode) & frozenset(METHODS[self.method])

    @property
    def keep(self) -> float | int:
        """The vision tokens kept when pruning, as routing passes it down (the ``keep`` of
        :func:`~ac2vla_rl.models.compaction.keep_count`): ``keep_count`` (an int number of
        tokens) when set, else ``keep_ratio`` (a float share)."""
        return self.keep_ratio if self.keep_count is None else self.keep_count

    @property
    def uses_router(self) -> bool:
        """True for the methods whose gates come from a learned router."""
        return self.method in ROUTER_METHODS

    def replace(self, **changes: Any) -> RoutingConfig:
        """A copy with ``changes``; an unknown option raises ``TypeError`` naming the accepted
        ones."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(
                f"unknown routing option(s) {', '.join(unknown)}; accepted: "
                f"{', '.join(sorted(known))}"
            )
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (stored in router checkpoints); without ``keep_count`` when it is None and
        without ``reuse`` when it is ``"key"``, so a config that does not set them has the dict
        (and checkpoint, and resume key) it had before the fields existed."""
        data = asdict(self)
        if data["keep_count"] is None:
            del data["keep_count"]
        if data["reuse"] == "key":
            del data["reuse"]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RoutingConfig:
        """From :meth:`to_dict`; unknown keys raise ``ValueError``."""
        return dataclass_from_dict(cls, data)
