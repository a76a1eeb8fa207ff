"""Per-step policy latency in closed loop: :class:`TimedPolicy`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.eval import TimedPolicy
    >>> timed = TimedPolicy(lambda td: td.set("action", torch.zeros(*td.batch_size, 7)))
    >>> out = timed(TensorDict({}, [2]))
    >>> out["timing", "policy_ms"].shape, bool((out["timing", "policy_ms"] >= 0).all())
    (torch.Size([2, 1]), True)
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from ac2vla_rl.eval.wrapper import PolicyWrapper
from ac2vla_rl.keys import POLICY_MS

__all__ = ["TimedPolicy"]


class TimedPolicy(PolicyWrapper):
    """Wraps a policy and writes its wall time on each call, in ms, as ``("timing",
    "policy_ms")`` ``[*B, 1]`` (every env of a batched call gets the call's time). On a CUDA
    device the time includes a synchronisation, so it is the step's real latency.

    :func:`~ac2vla_rl.eval.evaluate_success` reports its mean per step as ``latency_ms``. The
    wrapped policy's ``needs_cache``, ``cache_transform``, ``reset_noise`` and ``config`` are
    forwarded.
    """

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase]):
        super().__init__(policy)
        self.out_keys = [*self.out_keys, POLICY_MS]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cuda = torch.cuda.is_available() and str(getattr(self.policy, "device", "cpu")) != "cpu"
        t0 = time.perf_counter()
        out = self.policy(tensordict)
        if cuda:
            torch.cuda.synchronize()
        ms = 1000.0 * (time.perf_counter() - t0)
        out.set(POLICY_MS, torch.full((*out.batch_size, 1), ms, dtype=torch.float64))
        return out
