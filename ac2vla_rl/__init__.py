"""ac2vla_rl: AC2-VLA (action-context-aware adaptive computation) for VLA policies in TorchRL.

Subpackages are imported on demand so that ``import ac2vla_rl`` stays cheap:

- :mod:`ac2vla_rl.envs`: robosuite manipulation tasks as TorchRL environments, scripted experts.
- :mod:`ac2vla_rl.transforms`: ``ActionContextTransform`` and ``CognitionCacheTransform``.
- :mod:`ac2vla_rl.demos`: demonstration collection into, and loading from, a replay buffer.
- :mod:`ac2vla_rl.models`: the dense VLA (vision and instruction tokens, RoPE backbone, DiT head).
- :mod:`ac2vla_rl.policy`: ``DenseVLAPolicy``, a TensorDict policy with checkpoints.
- :mod:`ac2vla_rl.bc`: behaviour cloning of the teacher; :mod:`ac2vla_rl.eval`: success rates.

``DEFAULT_TEACHER`` is the path of the dense teacher shipped in this source tree's
``checkpoints/`` folder (an editable install, ``pip install -e .``, finds it), and
``DEFAULT_ROUTER`` the router distilled from it (``checkpoints/router.pt``), which routed
policies built from the default teacher load unless told otherwise.
"""

from __future__ import annotations

from pathlib import Path

__version__ = "0.1.0"

#: the shipped dense teacher checkpoint (see checkpoints/README.md, the model card)
DEFAULT_TEACHER = Path(__file__).resolve().parent.parent / "checkpoints" / "dense_teacher.pt"
#: the shipped router, distilled from DEFAULT_TEACHER (see checkpoints/ROUTER.md, its model card)
DEFAULT_ROUTER = DEFAULT_TEACHER.with_name("router.pt")

__all__ = ["DEFAULT_ROUTER", "DEFAULT_TEACHER", "__version__"]
