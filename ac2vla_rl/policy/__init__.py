"""TorchRL policies: the dense VLA teacher and the routed VLA, as ``TensorDictModule`` s.

- :mod:`~ac2vla_rl.policy.base`: :class:`VLAPolicyBase`, what both share (device, noise,
  ensembling, the one writer of the action, gate and route keys);
- :mod:`~ac2vla_rl.policy.dense`: :class:`DenseVLAPolicy` (every token, every layer, every
  step) and its checkpoint files;
- :mod:`~ac2vla_rl.policy.routed`: :class:`RoutedVLAPolicy` (the frozen teacher plus a router:
  cache reuse, token pruning, layer skipping) and router checkpoints.

Both write the same gate and route keys (:data:`ac2vla_rl.keys.GATE_KEYS`,
:data:`ac2vla_rl.keys.ROUTE_KEYS`), so dense and routed runs log alike.

Examples:
    >>> from ac2vla_rl.keys import GATE_KEYS, ROUTE_KEYS
    >>> from ac2vla_rl.models import VLAConfig
    >>> from ac2vla_rl.policy import DenseVLAPolicy
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2, head_width=32, head_heads=2)
    >>> DenseVLAPolicy(config=cfg).out_keys[2:] == [*GATE_KEYS, *ROUTE_KEYS]
    True
"""

from ac2vla_rl.policy.base import VLAPolicyBase
from ac2vla_rl.policy.dense import DenseVLAPolicy, load_dense_vla
from ac2vla_rl.policy.routed import (
    RoutedVLAPolicy,
    add_vision_pool_stats,
    config_fingerprint,
    load_router,
)

__all__ = [
    "DenseVLAPolicy",
    "RoutedVLAPolicy",
    "VLAPolicyBase",
    "add_vision_pool_stats",
    "config_fingerprint",
    "load_dense_vla",
    "load_router",
]
