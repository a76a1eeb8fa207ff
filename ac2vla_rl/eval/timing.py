"""Per-step policy latency in closed loop: :class:`TimedPolicy`, and :class:`PairedTimedPolicy`
(a reference policy timed on the same observations, interleaved).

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
from ac2vla_rl.keys import POLICY_MS, REFERENCE_MS

__all__ = ["PairedTimedPolicy", "TimedPolicy"]


def _timed_call(policy, tensordict: TensorDictBase, cuda: bool) -> tuple[TensorDictBase, float]:
    t0 = time.perf_counter()
    out = policy(tensordict)
    if cuda:
        torch.cuda.synchronize()
    return out, 1000.0 * (time.perf_counter() - t0)


def _on_cuda(policy) -> bool:
    return torch.cuda.is_available() and str(getattr(policy, "device", "cpu")) != "cpu"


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
        out, ms = _timed_call(self.policy, tensordict, _on_cuda(self.policy))
        out.set(POLICY_MS, torch.full((*out.batch_size, 1), ms, dtype=torch.float64))
        return out


class PairedTimedPolicy(TimedPolicy):
    """:class:`TimedPolicy` that also times a ``reference`` policy (e.g. the dense teacher) on
    the same observation at every call, in alternating order (the policy first on even calls,
    the reference first on odd ones), so machine noise falls on both alike. The reference acts
    on a copy of its input keys and its output is dropped: the episode is the policy's.

    Writes ``("timing", "policy_ms")`` and ``("timing", "reference_ms")`` ``[*B, 1]``;
    :func:`~ac2vla_rl.eval.evaluate_success` reports their means per step as ``latency_ms``
    and ``reference_latency_ms``, whose ratio is the policy's speed-up measured in one process.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.eval import PairedTimedPolicy
        >>> act = lambda td: td.set("action", torch.zeros(*td.batch_size, 7))
        >>> out = PairedTimedPolicy(act, act)(TensorDict({}, [2]))
        >>> sorted(k for k in out.keys(include_nested=True, leaves_only=True) if k[0] == "timing")
        [('timing', 'policy_ms'), ('timing', 'reference_ms')]
    """

    def __init__(
        self,
        policy: Callable[[TensorDictBase], TensorDictBase],
        reference: Callable[[TensorDictBase], TensorDictBase],
    ):
        super().__init__(policy)
        self.reference = reference
        self.out_keys = [*self.out_keys, REFERENCE_MS]
        self._calls = 0

    def _reference_ms(self, tensordict: TensorDictBase) -> float:
        keys = getattr(self.reference, "in_keys", None)
        td = tensordict.select(*keys, strict=False) if keys else tensordict.copy()
        return _timed_call(self.reference, td.clone(), _on_cuda(self.reference))[1]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        reference_first = self._calls % 2 == 1
        self._calls += 1
        if reference_first:
            ref_ms = self._reference_ms(tensordict)
        out, ms = _timed_call(self.policy, tensordict, _on_cuda(self.policy))
        if not reference_first:
            ref_ms = self._reference_ms(tensordict)
        shape = (*out.batch_size, 1)
        out.set(POLICY_MS, torch.full(shape, ms, dtype=torch.float64))
        out.set(REFERENCE_MS, torch.full(shape, ref_ms, dtype=torch.float64))
        return out
