"""The public TensorDict keys the policies write and read (docs/design.md), defined once.

Every part that reads or writes a gate, route or context key (the policies, the evaluation, the
Rerun logging, the benchmarks) names it through these constants. The cache entries under
``"cache"`` are :data:`CACHE_FIELDS`, laid out by :func:`ac2vla_rl.models.cache.cache_layout`.

Examples:
    >>> from ac2vla_rl.keys import GATE_KEYS, ROUTE_KEYS, FLOPS
    >>> GATE_KEYS[0], ROUTE_KEYS[-1] == FLOPS
    (('gates', 'cache'), True)
"""

from __future__ import annotations

__all__ = [
    "ACTION",
    "ACTION_CHUNK",
    "CACHE",
    "CACHE_FIELDS",
    "CACHE_HIT",
    "CACHE_REQUEST",
    "CONTEXT_KEYS",
    "FLOPS",
    "GATE_KEYS",
    "LAYER_MASK",
    "LAYER_PROBS",
    "POLICY_MS",
    "REFERENCE_MS",
    "P_CACHE",
    "P_FULL",
    "ROUTE_KEYS",
    "TOKEN_MASK",
    "TOKEN_SCORES",
]

#: the executed action [A] and this step's chunk [H+1, A]
ACTION = "action"
ACTION_CHUNK = "action_chunk"

#: gate outputs (scores in [0, 1]): p_cache [1], token keep scores [N_v], layer probabilities [L]
P_CACHE = ("gates", "cache")
TOKEN_SCORES = ("gates", "tokens")
LAYER_PROBS = ("gates", "layers")
GATE_KEYS = (P_CACHE, TOKEN_SCORES, LAYER_PROBS)
#: the token budget gate's p_full [1], written only by a router with that head (not in GATE_KEYS)
P_FULL = ("gates", "full")

#: route outputs: the decisions (bool) and the step's counted FLOPs
CACHE_REQUEST = ("route", "cache_request")
CACHE_HIT = ("route", "cache_hit")
TOKEN_MASK = ("route", "token_mask")
LAYER_MASK = ("route", "layer_mask")
FLOPS = ("route", "flops")
ROUTE_KEYS = (CACHE_REQUEST, CACHE_HIT, TOKEN_MASK, LAYER_MASK, FLOPS)

#: the policy's wall time on the step in ms (ac2vla_rl.eval.TimedPolicy)
POLICY_MS = ("timing", "policy_ms")
#: a reference policy's wall time on the same observation, in ms (ac2vla_rl.eval.PairedTimedPolicy)
REFERENCE_MS = ("timing", "reference_ms")

#: the action-context keys the router reads (ActionContextTransform + StepCounter)
CONTEXT_KEYS = ("prev_action", "action_delta_norm", "step_count")

#: the root of the cognition-cache entries, and the entries (CognitionCacheTransform)
CACHE = "cache"
CACHE_FIELDS = ("z", "key", "valid", "age", "hits", "requests", "chunk")
