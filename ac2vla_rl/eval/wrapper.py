"""A base for policies that wrap another: what evaluation asks of a policy, forwarded.

Examples:
    >>> from ac2vla_rl.eval.wrapper import PolicyWrapper
    >>> PolicyWrapper(lambda td: td).needs_cache
    False
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["PolicyWrapper"]


class PolicyWrapper(TensorDictModuleBase):
    """Holds ``policy`` and forwards ``reset_noise``, ``needs_cache``, ``cache_transform`` and
    ``config`` to it (what :func:`~ac2vla_rl.eval.evaluate_success` uses); the keys are the
    wrapped policy's."""

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase]):
        super().__init__()
        self.policy = policy
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = list(getattr(policy, "out_keys", ["action"]))

    def reset_noise(self, seed: int | None) -> None:
        """Forwarded to the wrapped policy (``evaluate_success`` reseeds it per episode)."""
        if hasattr(self.policy, "reset_noise"):
            self.policy.reset_noise(seed)

    @property
    def needs_cache(self) -> bool:
        """The wrapped policy's (a routed policy reusing features needs the cache state)."""
        return bool(getattr(self.policy, "needs_cache", False))

    def cache_transform(self):
        """The wrapped policy's cache transform."""
        return self.policy.cache_transform()

    @property
    def config(self) -> Any:
        """The wrapped policy's model configuration."""
        return self.policy.config
