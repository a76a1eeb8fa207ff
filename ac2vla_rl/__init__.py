"""ac2vla_rl: AC2-VLA (action-context-aware adaptive computation) for VLA policies in TorchRL.

Subpackages are imported lazily so that ``import ac2vla_rl`` stays cheap:

- :mod:`ac2vla_rl.envs`: robosuite manipulation tasks as TorchRL environments.
- :mod:`ac2vla_rl.transforms`: ``ActionContextTransform`` and ``CognitionCacheTransform``.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
