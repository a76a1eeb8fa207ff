"""Rerun visualisation of rollouts: token maps, gate timelines and cache hits.

- :mod:`ac2vla_rl.viz.rerun`: :class:`RerunLogger` (live, step by step), :func:`log_rollout`
  (after the fact), :func:`make_blueprint` (the viewer layout) and the documented entity paths
  (:data:`ENTITY_PATHS`; :data:`EVENT_PATHS` on the perturbed suite).
- :mod:`ac2vla_rl.viz.record`: closed-loop recording of the dense teacher or the routed policy
  and replay of stored rollouts (what ``python -m ac2vla_rl.viz`` runs).

Examples:
    >>> from ac2vla_rl.viz import ENTITY_PATHS
    >>> "camera/token_scores" in ENTITY_PATHS
    True
"""

from ac2vla_rl.viz.rerun import (
    ENTITY_PATHS,
    EVENT_PATHS,
    STEP_ENTITY_PATHS,
    TIMELINES,
    RerunLogger,
    close_recording,
    log_rollout,
    make_blueprint,
    open_recording,
    token_colors,
    token_geometry,
    token_overlay,
)

__all__ = [
    "ENTITY_PATHS",
    "EVENT_PATHS",
    "STEP_ENTITY_PATHS",
    "TIMELINES",
    "RerunLogger",
    "close_recording",
    "log_rollout",
    "make_blueprint",
    "open_recording",
    "token_colors",
    "token_geometry",
    "token_overlay",
]
