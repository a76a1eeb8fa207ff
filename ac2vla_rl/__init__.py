"""ac2vla_rl: AC2-VLA (action-context-aware adaptive computation) for VLA policies in TorchRL.

Subpackages are imported on demand so that ``import ac2vla_rl`` stays cheap:

- :mod:`ac2vla_rl.envs`: robosuite manipulation tasks as TorchRL environments, scripted experts.
- :mod:`ac2vla_rl.transforms`: ``ActionContextTransform`` and ``CognitionCacheTransform``.
- :mod:`ac2vla_rl.demos`: demonstration collection into, and loading from, a replay buffer.
- :mod:`ac2vla_rl.models`: the dense VLA (vision and instruction tokens, RoPE backbone, DiT head).
- :mod:`ac2vla_rl.policy`: ``DenseVLAPolicy``, a TensorDict policy with checkpoints.
- :mod:`ac2vla_rl.bc`: behaviour cloning of the teacher; :mod:`ac2vla_rl.eval`: success rates.

The shipped weights are package data, in ``ac2vla_rl/checkpoints/``, so every install (a wheel,
``pip install .`` or ``pip install -e .``) finds them: ``DEFAULT_TEACHER`` is the dense teacher,
``DEFAULT_ROUTER`` the router distilled from it, which routed policies built from the default
teacher load unless told otherwise, and ``DEFAULT_VISUAL_ONLY_ROUTER`` the baseline router
without action-context inputs (the tables' ``visual-only`` row). Their model cards are
``checkpoints/README.md`` and ``checkpoints/ROUTER.md`` in the source tree.
"""

from __future__ import annotations

from pathlib import Path

__version__ = "0.1.0"

_SHIPPED = Path(__file__).resolve().parent / "checkpoints"
#: the shipped dense teacher checkpoint (see checkpoints/README.md, the model card)
DEFAULT_TEACHER = _SHIPPED / "dense_teacher.pt"
#: the shipped router, distilled from DEFAULT_TEACHER (see checkpoints/ROUTER.md, its model card)
DEFAULT_ROUTER = _SHIPPED / "router.pt"
#: the visual-only baseline router (no action-context inputs), distilled from DEFAULT_TEACHER
#: with the shipped router's recipe (``experiments/distill_router.py --method visual-only``)
DEFAULT_VISUAL_ONLY_ROUTER = _SHIPPED / "visual_only_router.pt"

__all__ = [
    "DEFAULT_ROUTER",
    "DEFAULT_TEACHER",
    "DEFAULT_VISUAL_ONLY_ROUTER",
    "__version__",
]
