"""Robosuite manipulation tasks as TorchRL environments.

Importing this package sets ``MUJOCO_GL=egl`` when it is unset (before robosuite and MuJoCo are
imported), so offscreen rendering works headless. ``make_env(task, perturb="default")`` runs the
perturbed suite (a seeded mid-episode object displacement; :mod:`ac2vla_rl.envs.perturbation`).

Examples:
    >>> from ac2vla_rl.envs import TASKS, make_env
    >>> env = make_env("Lift", pixels=False)
    >>> td = env.rollout(3)
    >>> TASKS["Lift"].instruction
    'lift the red cube'
"""

from ac2vla_rl.envs.rendering import ensure_gl_backend

ensure_gl_backend()

from ac2vla_rl.envs.experts import ExpertNoise, ScriptedExpert, make_expert_env  # noqa: E402
from ac2vla_rl.envs.perturbation import (  # noqa: E402
    DEFAULT_PERTURBATIONS,
    Perturbation,
    PerturbationEvent,
    resolve_perturbation,
)
from ac2vla_rl.envs.robosuite_env import (  # noqa: E402
    IMAGE_SIZE_RANGE,
    PROPRIO_KEYS,
    RobosuiteEnv,
    RobosuiteWrapper,
    build_robosuite_env,
    make_env,
)
from ac2vla_rl.envs.tasks import PLACEMENTS, TASKS, TaskSpec, get_task, task_names  # noqa: E402

__all__ = [
    "DEFAULT_PERTURBATIONS",
    "IMAGE_SIZE_RANGE",
    "PLACEMENTS",
    "PROPRIO_KEYS",
    "TASKS",
    "ExpertNoise",
    "Perturbation",
    "PerturbationEvent",
    "RobosuiteEnv",
    "RobosuiteWrapper",
    "TaskSpec",
    "build_robosuite_env",
    "ScriptedExpert",
    "get_task",
    "make_env",
    "make_expert_env",
    "resolve_perturbation",
    "task_names",
]
