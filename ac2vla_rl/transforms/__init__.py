"""TorchRL transforms carrying AC2-VLA's action context and cognition-cache state."""

from ac2vla_rl.transforms.action_context import (
    ACTION_DELTA_KEY,
    ACTION_DELTA_NORM_KEY,
    PREV_ACTION_KEY,
    STEP_COUNT_KEY,
    ActionContextTransform,
    find_step_counter,
    has_step_count,
    quantize_delta_norm,
)
from ac2vla_rl.transforms.cognition_cache import (
    CACHE_FIELDS,
    CACHE_KEY,
    CognitionCacheTransform,
    cache_hit_rate,
)

__all__ = [
    "ACTION_DELTA_KEY",
    "ACTION_DELTA_NORM_KEY",
    "CACHE_FIELDS",
    "CACHE_KEY",
    "PREV_ACTION_KEY",
    "STEP_COUNT_KEY",
    "ActionContextTransform",
    "CognitionCacheTransform",
    "cache_hit_rate",
    "find_step_counter",
    "has_step_count",
    "quantize_delta_norm",
]
