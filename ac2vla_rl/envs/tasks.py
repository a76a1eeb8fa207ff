"""The task registry: robosuite manipulation tasks with a natural-language instruction each.

Every registered task has a stable integer ``task_id`` (the VLA policy reads it and looks the
instruction up here), a default horizon, and two object-placement presets:

- ``"default"``: robosuite's own placement ranges (narrow: Lift's cube moves by only +-3 cm);
- ``"wide"``: wider ranges, so that a policy has to look at the image to succeed (the default for
  this project's suite, see docs/design.md "Validity: the policy must need its eyes").

Examples:
    >>> from ac2vla_rl.envs import TASKS, get_task
    >>> sorted(TASKS)
    ['Door', 'Lift', 'PickPlaceCan', 'Stack']
    >>> get_task("Lift").instruction
    'lift the red cube'
    >>> get_task(3).name
    'Door'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

__all__ = ["PLACEMENTS", "TASKS", "TaskSpec", "get_task", "task_names"]

#: The accepted values of ``RobosuiteEnv(placement=...)``.
PLACEMENTS = ("wide", "default")


@dataclass(frozen=True)
class TaskSpec:
    """One registered task.

    Attributes:
        name: registry name (``"Lift"``).
        env_name: the robosuite environment class name passed to ``robosuite.make``.
        instruction: the natural-language instruction the VLA policy is conditioned on.
        task_id: stable integer id, the ``task_id`` observation.
        horizon: default episode length in control steps (at ``control_freq=20``).
        env_kwargs: extra keyword arguments for ``robosuite.make``.
        wide_placement: builds the ``placement_initializer`` of the ``"wide"`` preset for the
            task's table offset, or ``None`` when robosuite's own ranges are already wide.
        table_offset: the robosuite task's table centre (the placement samplers' reference).
        camera: the robosuite camera rendered into ``pixels`` (``agentview`` for the tabletop
            tasks; Door's agentview barely shows the door, so it uses ``sideview``).
    """

    name: str
    env_name: str
    instruction: str
    task_id: int
    horizon: int
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    wide_placement: Callable[[np.ndarray], Any] | None = None
    table_offset: tuple[float, float, float] = (0.0, 0.0, 0.8)
    camera: str = "agentview"


def _build_cube_sampler(x: float, y: float, z_offset: float, table_offset: np.ndarray):
    from robosuite.utils.placement_samplers import UniformRandomSampler

    return UniformRandomSampler(
        name="ObjectSampler",
        mujoco_objects=None,
        x_range=[-x, x],
        y_range=[-y, y],
        rotation=None,
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=table_offset,
        z_offset=z_offset,
    )


def _cube_sampler(x: float, y: float, z_offset: float = 0.01) -> Callable[[np.ndarray], Any]:
    """A uniform sampler over +-``x`` by +-``y`` metres around the table centre, any yaw.

    A ``functools.partial`` of a module-level function, so that a :class:`TaskSpec` pickles
    (spawned env workers receive it).
    """
    return partial(_build_cube_sampler, x, y, z_offset)


def _door_sampler(table_offset: np.ndarray):
    from robosuite.utils.placement_samplers import UniformRandomSampler

    # robosuite's default: x in [0.07, 0.09], y in [-0.01, 0.01]; the rotation range is kept.
    return UniformRandomSampler(
        name="ObjectSampler",
        mujoco_objects=None,
        x_range=[0.03, 0.11],
        y_range=[-0.10, 0.10],
        rotation=(-np.pi / 2.0 - 0.25, -np.pi / 2.0),
        rotation_axis="z",
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=table_offset,
    )


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="Lift",
            env_name="Lift",
            instruction="lift the red cube",
            task_id=0,
            horizon=150,
            wide_placement=_cube_sampler(0.12, 0.12),
        ),
        TaskSpec(
            name="Stack",
            env_name="Stack",
            instruction="stack the red cube on the green cube",
            task_id=1,
            horizon=250,
            wide_placement=_cube_sampler(0.12, 0.12),
        ),
        TaskSpec(
            name="PickPlaceCan",
            env_name="PickPlaceCan",
            instruction="pick up the can and place it in its bin",
            task_id=2,
            horizon=300,
            # robosuite already spreads the can over the whole start bin.
            wide_placement=None,
        ),
        TaskSpec(
            name="Door",
            env_name="Door",
            instruction="open the door",
            task_id=3,
            horizon=200,
            # no latch: the handle need not be turned before the door swings open
            env_kwargs={"use_latch": False},
            wide_placement=_door_sampler,
            table_offset=(-0.2, -0.35, 0.8),
            camera="sideview",
        ),
    )
}

_BY_ID = {spec.task_id: spec for spec in TASKS.values()}


def task_names() -> list[str]:
    """The registered task names, in ``task_id`` order."""
    return [_BY_ID[i].name for i in sorted(_BY_ID)]


def get_task(task: str | int | TaskSpec) -> TaskSpec:
    """Look a task up by name (``"Lift"``) or by ``task_id`` (``0``).

    Raises:
        KeyError: the task is not registered; the message lists the registered tasks.
    """
    if isinstance(task, TaskSpec):
        return task
    if isinstance(task, (int, np.integer)) and not isinstance(task, bool):
        if int(task) in _BY_ID:
            return _BY_ID[int(task)]
        raise KeyError(
            f"unknown task_id {int(task)}; registered task ids: "
            + ", ".join(f"{i} ({_BY_ID[i].name})" for i in sorted(_BY_ID))
        )
    if isinstance(task, str) and task in TASKS:
        return TASKS[task]
    raise KeyError(f"unknown task {task!r}; registered tasks: {', '.join(task_names())}")
