"""TorchRL policies: the dense VLA teacher and the routed VLA, as ``TensorDictModule`` s.

- :mod:`~ac2vla_rl.policy.dense`: :class:`DenseVLAPolicy` (every token, every layer, every
  step) and its checkpoint files;
- :mod:`~ac2vla_rl.policy.routed`: :class:`RoutedVLAPolicy` (the frozen teacher plus a router:
  cache reuse, token pruning, layer skipping) and router checkpoints.

Both write the same gate and route keys (``GATE_KEYS``, ``ROUTE_KEYS``), so dense and routed
runs log alike.

Examples:
    >>> from ac2vla_rl.policy import GATE_KEYS, ROUTE_KEYS
    >>> GATE_KEYS[0], ROUTE_KEYS[-1]
    (('gates', 'cache'), ('route', 'flops'))
"""

from ac2vla_rl.policy.dense import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    GATE_KEYS,
    ROUTE_KEYS,
    DenseVLAPolicy,
    load_dense_vla,
)
from ac2vla_rl.policy.routed import (
    CACHE_ENTRIES,
    CONTEXT_KEYS,
    ROUTER_FORMAT,
    ROUTER_VERSION,
    RoutedVLAPolicy,
    add_vision_pool_stats,
    config_fingerprint,
    load_router,
)

__all__ = [
    "CACHE_ENTRIES",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CONTEXT_KEYS",
    "GATE_KEYS",
    "ROUTER_FORMAT",
    "ROUTER_VERSION",
    "ROUTE_KEYS",
    "DenseVLAPolicy",
    "RoutedVLAPolicy",
    "add_vision_pool_stats",
    "config_fingerprint",
    "load_dense_vla",
    "load_router",
]
