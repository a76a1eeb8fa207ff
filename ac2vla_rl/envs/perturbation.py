"""The perturbed suite: one seeded mid-episode disturbance an open-loop action chunk cannot see.

Once per episode, at a control step drawn uniformly in a task-specific window
(:attr:`Perturbation.window`, inclusive), the task object is displaced by a distance drawn
uniformly in :attr:`Perturbation.distance` (metres), in a random direction that keeps the task
solvable:

- ``Lift`` (:func:`displace_lift_cube`): the cube slides on the table, same height and
  orientation, its centre kept in the ``"wide"`` placement area (+-12 cm around the table's
  centre); only while it rests on the table and is not grasped;
- ``Stack`` (:func:`displace_stack_base`): the base cube (green, cube B) likewise, its centre
  kept at least :data:`STACK_MIN_SEPARATION` from cube A's (never under or into it); only while
  cube A is not on it;
- ``PickPlaceCan`` (:func:`displace_can`): the can slides within its start bin (the area
  robosuite samples it in, less its radius); only while it stands on the bin's floor, not
  grasped;
- ``Door`` (:func:`push_door`): when the door is open by at least the drawn distance (measured
  along the handle's arc), it is *pushed back toward closed*: the hinge angle drops by
  ``distance / r`` (``r``: the handle's horizontal distance to the hinge axis), so the handle
  moves ``distance`` along its arc. When it is still (nearly) closed, the whole door (frame,
  panel and handle) is moved in the horizontal plane instead (the door body's
  ``model.body_pos``, as robosuite's own placement sets it, then ``mj_forward``): the handle
  an open-loop chunk aims for is somewhere else. The door stays in :data:`DOOR_AREA` (the
  ``"wide"`` placement area, grown away from the robot).

Free objects are moved through their free joint (``sim.data.set_joint_qpos``, velocity zeroed,
then ``sim.forward()``). A candidate position is kept only when it lies in the task's area and
the moved object penetrates nothing it was not already touching (the robot, the other cube, the
bin's walls); otherwise the next direction is tried (24 directions, 15 degrees apart, nearest to
the drawn one first). When no direction fits, or the object is grasped or lifted, the
disturbance is skipped for that episode (:attr:`PerturbationEvent.status` ``"skipped"``, with
the reason).

:class:`~ac2vla_rl.envs.RobosuiteEnv` applies it **at the start of the step whose index (the
0-based count of steps taken in the episode) equals the drawn step, before that step's action
is applied**: the action was chosen from the old scene, the physics step then runs in the new
one, and that step's output (its ``"next"`` observation, pixels included) shows the object
moved, with ``perturbed`` True. The step, distance and direction are drawn at reset from
``numpy.random.default_rng([seed, 0x9E37])``, ``seed`` being the integer the reset's placement
draw is seeded with: the same env seed gives the same disturbance, and the initial scene is the
same with and without it. An episode that ends before the drawn step has no disturbance (its
event stays ``"pending"``). The env's ``last_perturbation`` tells what happened; in a
``ParallelEnv`` it lives in the workers, and the ``perturbed`` key is what reaches the parent.

To try other settings, pass ``perturb=Perturbation(...)`` (or the string form), or edit
:data:`DEFAULT_PERTURBATIONS` here: spawned env workers import this module afresh, so changing
the dict at run time reaches only envs built in the same process.

Examples:
    >>> from ac2vla_rl.envs.perturbation import DEFAULT_PERTURBATIONS, resolve_perturbation
    >>> resolve_perturbation("Lift", "steps=8-25,cm=4-8")
    Perturbation(window=(8, 25), distance=(0.04, 0.08))
    >>> resolve_perturbation("Lift", "default") == DEFAULT_PERTURBATIONS["Lift"]
    True
    >>> resolve_perturbation("Door", None) is None
    True
    >>> from ac2vla_rl.envs import RobosuiteEnv
    >>> env = RobosuiteEnv("Lift", pixels=False, perturb="steps=3-3,cm=5-5")
    >>> _ = env.set_seed(0)
    >>> td = env.rollout(5)
    >>> td["next", "perturbed"].squeeze(-1).tolist()
    [False, False, False, True, False]
    >>> event = env.last_perturbation
    >>> event.status, event.step, round(float(event.moved), 3)
    ('applied', 3, 0.05)
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ac2vla_rl.envs.tasks import TaskSpec, get_task

__all__ = [
    "DEFAULT_PERTURBATIONS",
    "DOOR_AREA",
    "MAX_DISTANCE",
    "PERTURB_HELP",
    "PERTURB_SEED_SALT",
    "STACK_MIN_SEPARATION",
    "Perturbation",
    "PerturbationEvent",
    "apply_perturbation",
    "displace_can",
    "displace_lift_cube",
    "displace_stack_base",
    "plan_perturbation",
    "push_door",
    "resolve_perturbation",
]

#: the largest accepted displacement (metres): the areas objects are kept in are 20-30 cm across
MAX_DISTANCE = 0.2
#: mixed with the reset's seed integer into the perturbation's own generator
PERTURB_SEED_SALT = 0x9E37
#: Stack: least xy distance (m) between cube B's new centre and cube A's (cube half-diagonals
#: 2.8 + 3.5 cm, plus room for the fingers)
STACK_MIN_SEPARATION = 0.08
#: Door: where a moved door's body may stand, ``((x_lo, x_hi), (y_lo, y_hi))`` metres relative
#: to the table offset: the ``"wide"`` placement area (x 0.03 to 0.11, y -0.10 to 0.10; tasks.py)
#: grown by 5 cm away from the robot (+x, -y). Closer to the robot than the wide area, the
#: opening door runs into the arm (the expert fails most episodes at y +0.15, or x -0.02 with
#: y +0.10).
DOOR_AREA = ((0.03, 0.16), (-0.15, 0.10))

# the "wide" placement area of Lift and Stack (tasks.py): half-extents around the table centre
_TABLE_AREA_HALF = (0.12, 0.12)
_N_DIRECTIONS = 24
_RESTING_TOL = 0.005  # m above the resting height that still counts as resting
_PENETRATION_TOL = 0.001  # m of new penetration that rejects a candidate position


@dataclass(frozen=True)
class Perturbation:
    """A perturbed suite's disturbance: when it happens and how far the object moves.

    Attributes:
        window: ``(start, end)``: the control step (0-based, inclusive) is drawn uniformly in
            it; ``0 <= start <= end``.
        distance: ``(lo, hi)`` metres: the displacement is drawn uniformly in it;
            ``0 < lo <= hi <=`` :data:`MAX_DISTANCE`.

    Raises:
        ValueError: a bad window or distance (the message says what is accepted).

    Examples:
        >>> from ac2vla_rl.envs.perturbation import Perturbation
        >>> Perturbation((8, 25), (0.04, 0.08)).spec_string()
        'steps=8-25,cm=4-8'
        >>> Perturbation((5, 2))
        Traceback (most recent call last):
        ...
        ValueError: Perturbation window (5, 2): accepted: (start, end) control steps, integers with 0 <= start <= end
    """

    window: tuple[int, int]
    distance: tuple[float, float] = (0.04, 0.08)

    def __post_init__(self) -> None:
        object.__setattr__(self, "window", _check_window(self.window))
        object.__setattr__(self, "distance", _check_distance(self.distance))

    def spec_string(self) -> str:
        """The command-line form, ``"steps=A-B,cm=LO-HI"``."""
        lo, hi = (f"{100 * d:.4g}" for d in self.distance)
        return f"steps={self.window[0]}-{self.window[1]},cm={lo}-{hi}"


def _pair(value: Any, what: str, accepted: str) -> tuple[Any, Any]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"Perturbation {what} {value!r}: accepted: {accepted}")
    return value[0], value[1]


def _check_window(window: Any) -> tuple[int, int]:
    accepted = "(start, end) control steps, integers with 0 <= start <= end"
    start, end = _pair(window, "window", accepted)
    ok = all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (start, end)
    ) and (0 <= start <= end)
    if not ok:
        raise ValueError(f"Perturbation window {tuple(window)!r}: accepted: {accepted}")
    return int(start), int(end)


def _check_distance(distance: Any) -> tuple[float, float]:
    accepted = f"(lo, hi) metres, numbers with 0 < lo <= hi <= {MAX_DISTANCE}"
    lo, hi = _pair(distance, "distance", accepted)
    try:
        lo_f, hi_f = float(lo), float(hi)
    except (TypeError, ValueError):
        raise ValueError(f"Perturbation distance {distance!r}: accepted: {accepted}") from None
    if isinstance(lo, bool) or isinstance(hi, bool) or not 0.0 < lo_f <= hi_f <= MAX_DISTANCE:
        raise ValueError(f"Perturbation distance {tuple(distance)!r}: accepted: {accepted}")
    return lo_f, hi_f


#: Each task's default disturbance (easy to change: the other settings derive from it), chosen
#: on the selection seeds 40000-40009 by ``benchmarks/perturb_calibration.py``
#: (``results/perturbation/calibration.json``): among windows placed before and around the
#: scripted expert's first grasp and distances of 4-6 and 6-8 cm, the one where the experts
#: keep >= 90% and the dense teacher minus chunk-stride-8 is largest (ties: the later window,
#: then the larger distance).
DEFAULT_PERTURBATIONS: dict[str, Perturbation] = {
    "Lift": Perturbation(window=(7, 18), distance=(0.04, 0.06)),
    "Stack": Perturbation(window=(18, 29), distance=(0.06, 0.08)),
    "PickPlaceCan": Perturbation(window=(27, 43), distance=(0.06, 0.08)),
    "Door": Perturbation(window=(11, 27), distance=(0.04, 0.06)),
}

#: what :func:`resolve_perturbation` accepts (help text of the ``--perturb`` flags)
PERTURB_HELP = (
    "mid-episode object displacement: 'none' (the standard suite), 'default' (the task's "
    "default), or 'steps=A-B,cm=LO-HI' (at a control step drawn in A..B, inclusive, the object "
    "moves by LO..HI cm; either part alone keeps the task's default for the other)"
)

_NUMBER = r"\d+(?:\.\d*)?|\.\d+"
_RANGE = re.compile(rf"^\s*({_NUMBER})\s*(?:-\s*({_NUMBER})\s*)?$")


def _accepted(task: str) -> str:
    return (
        "accepted: None or 'none' (no perturbation), 'default' (the task's: "
        f"{DEFAULT_PERTURBATIONS[task].spec_string()} for {task}), a string "
        "'steps=A-B,cm=LO-HI' (control steps A to B inclusive, LO to HI centimetres, e.g. "
        "'steps=8-25,cm=4-8'; 'steps=A' or 'cm=D' for a single value; either part may be left "
        "out to keep the task's default), a Perturbation, or a dict with 'window' (steps) "
        "and/or 'distance' (metres)"
    )


def _parse(task: str, text: str) -> Perturbation:
    default = DEFAULT_PERTURBATIONS[task]
    parts: dict[str, tuple[float, float]] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip().lower()
        match = _RANGE.match(value) if sep else None
        if name not in ("steps", "cm") or match is None or name in parts:
            raise ValueError(f"perturb={text!r} cannot be read; {_accepted(task)}")
        lo = float(match.group(1))
        hi = float(match.group(2)) if match.group(2) is not None else lo
        parts[name] = (lo, hi)
    window = default.window
    if "steps" in parts:
        lo, hi = parts["steps"]
        if lo != int(lo) or hi != int(hi):
            raise ValueError(f"perturb={text!r}: steps must be whole numbers; {_accepted(task)}")
        window = (int(lo), int(hi))
    distance = default.distance
    if "cm" in parts:
        distance = (parts["cm"][0] / 100.0, parts["cm"][1] / 100.0)
    try:
        return Perturbation(window, distance)
    except ValueError as err:
        raise ValueError(f"perturb={text!r}: {err}") from None


def resolve_perturbation(
    task: str | int | TaskSpec, spec: Perturbation | Mapping[str, Any] | str | None
) -> Perturbation | None:
    """The :class:`Perturbation` a ``perturb=`` argument names for ``task``, or None.

    Accepted: ``None`` or ``"none"`` (the standard suite), ``"default"`` (the task's entry of
    :data:`DEFAULT_PERTURBATIONS`), ``"steps=A-B,cm=LO-HI"`` (the command-line form; either part
    alone keeps the default of the other), a :class:`Perturbation`, or a dict with ``window``
    and/or ``distance`` (metres).

    Raises:
        KeyError: unknown task.
        ValueError: anything else (the message lists what is accepted).

    Examples:
        >>> from ac2vla_rl.envs.perturbation import resolve_perturbation
        >>> resolve_perturbation("Stack", "cm=5")
        Perturbation(window=(18, 29), distance=(0.05, 0.05))
        >>> resolve_perturbation("Stack", {"window": (10, 12)})
        Perturbation(window=(10, 12), distance=(0.06, 0.08))
    """
    name = get_task(task).name
    if spec is None or isinstance(spec, Perturbation):
        return spec
    if isinstance(spec, str):
        text = spec.strip()
        if text.lower() == "none":
            return None
        if text.lower() == "default":
            return DEFAULT_PERTURBATIONS[name]
        return _parse(name, text)
    if isinstance(spec, Mapping):
        unknown = set(spec) - {"window", "distance"}
        if unknown:
            raise ValueError(f"perturb dict has unknown keys {sorted(unknown)}; {_accepted(name)}")
        default = DEFAULT_PERTURBATIONS[name]
        return Perturbation(
            window=spec.get("window", default.window),
            distance=spec.get("distance", default.distance),
        )
    raise ValueError(f"perturb={spec!r} ({type(spec).__name__}); {_accepted(name)}")


# --------------------------------------------------------------------------------------------
# one episode's disturbance
# --------------------------------------------------------------------------------------------
@dataclass
class PerturbationEvent:
    """One episode's disturbance: drawn at reset, then applied or skipped at its step.

    Attributes:
        step: the step index it happens at (the 0-based count of steps taken before it).
        distance: the drawn displacement (m).
        angle: the drawn direction (rad, world frame, about z); the applied direction is the
            nearest one (15 degree steps) that keeps the object in its area.
        status: ``"pending"`` (not reached yet; also when the episode ends first),
            ``"applied"`` or ``"skipped"``.
        kind: what moved: ``"table"`` (Lift, Stack), ``"bin"`` (PickPlaceCan), ``"hinge"``
            (Door pushed back toward closed) or ``"frame"`` (the whole door moved).
        reason: why it was skipped.
        before, after: the object's reference point (the cube's, cube B's, the can's centre;
            the door handle) just before and after the displacement, world frame (m).
    """

    step: int
    distance: float
    angle: float
    status: str = "pending"
    kind: str | None = None
    reason: str | None = None
    before: np.ndarray | None = field(default=None, repr=False)
    after: np.ndarray | None = field(default=None, repr=False)

    @property
    def applied(self) -> bool:
        return self.status == "applied"

    @property
    def displacement(self) -> np.ndarray | None:
        """``after - before`` (m), when applied."""
        if self.before is None or self.after is None:
            return None
        return self.after - self.before

    @property
    def moved(self) -> float | None:
        """The norm of :attr:`displacement` (m; for a hinge push the handle's chord, a
        fraction of a millimetre shorter than its arc ``distance``)."""
        d = self.displacement
        return None if d is None else float(np.linalg.norm(d))

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly summary (for logs)."""
        d = self.displacement
        return {
            "step": self.step,
            "distance": self.distance,
            "angle": self.angle,
            "status": self.status,
            "kind": self.kind,
            "reason": self.reason,
            "displacement": None if d is None else [float(x) for x in d],
        }


def plan_perturbation(perturbation: Perturbation, seed: int) -> PerturbationEvent:
    """Draw an episode's step, distance and direction from ``default_rng([seed, salt])``.

    Examples:
        >>> from ac2vla_rl.envs.perturbation import Perturbation, plan_perturbation
        >>> p = Perturbation((8, 25))
        >>> plan_perturbation(p, 7) == plan_perturbation(p, 7)
        True
    """
    rng = np.random.default_rng([int(seed), PERTURB_SEED_SALT])
    start, end = perturbation.window
    lo, hi = perturbation.distance
    step = int(rng.integers(start, end + 1))
    distance = float(rng.uniform(lo, hi))
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    return PerturbationEvent(step=step, distance=distance, angle=angle)


# --------------------------------------------------------------------------------------------
# moving things in the simulation
# --------------------------------------------------------------------------------------------
def _directions(angle: float) -> list[np.ndarray]:
    """Unit xy vectors: the drawn direction, then alternately 15 degrees either side."""
    step = 2.0 * math.pi / _N_DIRECTIONS
    order = [0] + [s * k for k in range(1, _N_DIRECTIONS // 2 + 1) for s in (1, -1)]
    angles = [angle + k * step for k in order[:_N_DIRECTIONS]]
    return [np.array([math.cos(a), math.sin(a)]) for a in angles]


def _root_geoms(sim, body_name: str) -> set[int]:
    """Ids of the geoms of ``body_name``'s whole top-level body tree."""
    model = sim.model._model
    root = model.body_rootid[model.body(body_name).id]
    return {g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == root}


def _contacts(sim, geoms: set[int]) -> dict[tuple[int, int], float]:
    """(object geom, other geom) -> the deepest contact distance, for ``geoms``' contacts."""
    data = sim.data._data
    out: dict[tuple[int, int], float] = {}
    for i in range(data.ncon):
        g1, g2 = (int(g) for g in data.contact.geom[i])
        if (g1 in geoms) == (g2 in geoms):
            continue
        pair = (g1, g2) if g1 in geoms else (g2, g1)
        out[pair] = min(out.get(pair, math.inf), float(data.contact.dist[i]))
    return out


def _penetrates(sim, geoms: set[int], before: dict[tuple[int, int], float]) -> bool:
    """Whether ``geoms`` penetrate something deeper than they did ``before``."""
    return any(
        dist < min(before.get(pair, 0.0), 0.0) - _PENETRATION_TOL
        for pair, dist in _contacts(sim, geoms).items()
    )


def _slide_free_object(
    env,
    event: PerturbationEvent,
    joint: str,
    body: str,
    inside: Callable[[np.ndarray], bool],
    kind: str,
) -> None:
    """Slide a free-jointed object horizontally by ``event.distance``: the first direction
    (nearest the drawn one) whose end point is ``inside`` the area and penetrates nothing new."""
    sim = env.sim
    body_id = sim.model._model.body(body).id
    dof = sim.model._model.jnt_dofadr[sim.model._model.joint(joint).id]
    qpos = np.array(sim.data.get_joint_qpos(joint), dtype=np.float64)
    qvel = np.array(sim.data._data.qvel[dof : dof + 6])
    geoms = _root_geoms(sim, body)
    before_contacts = _contacts(sim, geoms)
    before = np.array(sim.data._data.xpos[body_id])
    for direction in _directions(event.angle):
        target = qpos.copy()
        target[:2] += event.distance * direction
        if not inside(target[:3]):
            continue
        sim.data.set_joint_qpos(joint, target)
        sim.data._data.qvel[dof : dof + 6] = 0.0
        sim.forward()
        if _penetrates(sim, geoms, before_contacts):
            continue
        event.status, event.kind = "applied", kind
        event.before, event.after = before, np.array(sim.data._data.xpos[body_id])
        return
    sim.data.set_joint_qpos(joint, qpos)
    sim.data._data.qvel[dof : dof + 6] = qvel
    sim.forward()
    _skip(event, "no direction keeps the object in its area without hitting something")


def _skip(event: PerturbationEvent, reason: str) -> None:
    event.status, event.reason = "skipped", reason


def _resting_and_free(env, obj, support_z: float) -> str | None:
    """Why ``obj`` may not be moved (grasped, or not resting on its support), or None."""
    if env._check_grasp(gripper=env.robots[0].gripper, object_geoms=obj):
        return f"{obj.name} is grasped"
    z = float(env.sim.data._data.xpos[env.sim.model._model.body(obj.root_body).id][2])
    rest = support_z - float(obj.bottom_offset[2])
    if z > rest + _RESTING_TOL:
        return f"{obj.name} is not resting (z {z:.3f} m, resting at {rest:.3f} m)"
    return None


def _in_box(centre: np.ndarray, half: tuple[float, float]) -> Callable[[np.ndarray], bool]:
    def inside(pos: np.ndarray) -> bool:
        return bool(abs(pos[0] - centre[0]) <= half[0] and abs(pos[1] - centre[1]) <= half[1])

    return inside


def displace_lift_cube(env, event: PerturbationEvent) -> None:
    """Lift: slide the cube on the table (same height), kept in the wide placement area."""
    table = np.asarray(env.table_offset, dtype=np.float64)
    why = _resting_and_free(env, env.cube, table[2])
    if why is not None:
        return _skip(event, why)
    inside = _in_box(table, _TABLE_AREA_HALF)
    _slide_free_object(env, event, env.cube.joints[0], env.cube.root_body, inside, "table")


def displace_stack_base(env, event: PerturbationEvent) -> None:
    """Stack: slide cube B (the base) on the table, kept in the wide placement area and at least
    :data:`STACK_MIN_SEPARATION` from cube A."""
    table = np.asarray(env.table_offset, dtype=np.float64)
    why = _resting_and_free(env, env.cubeB, table[2])
    if why is not None:
        return _skip(event, why)
    sim = env.sim
    touching = _contacts(sim, _root_geoms(sim, env.cubeB.root_body))
    a_geoms = _root_geoms(sim, env.cubeA.root_body)
    if any(other in a_geoms for _, other in touching):
        return _skip(event, "cube A touches cube B")
    cube_a = np.array(sim.data._data.xpos[sim.model._model.body(env.cubeA.root_body).id])
    in_area = _in_box(table, _TABLE_AREA_HALF)

    def inside(pos: np.ndarray) -> bool:
        return in_area(pos) and float(np.linalg.norm(pos[:2] - cube_a[:2])) >= (
            STACK_MIN_SEPARATION
        )

    _slide_free_object(env, event, env.cubeB.joints[0], env.cubeB.root_body, inside, "table")


def displace_can(env, event: PerturbationEvent) -> None:
    """PickPlaceCan: slide the can within its start bin (robosuite's sampling area there, less
    the can's radius)."""
    can = env.objects[env.object_id]
    bin1 = np.asarray(env.bin1_pos, dtype=np.float64)
    why = _resting_and_free(env, can, bin1[2])
    if why is not None:
        return _skip(event, why)
    size = np.asarray(env.bin_size, dtype=np.float64)
    radius = float(can.horizontal_radius)
    half = (size[0] / 2 - 0.05 - radius, size[1] / 2 - 0.05 - radius)
    _slide_free_object(env, event, can.joints[0], can.root_body, _in_box(bin1, half), "bin")


def push_door(env, event: PerturbationEvent) -> None:
    """Door: push an open door back toward closed by ``event.distance`` along the handle's arc;
    move a (nearly) closed one, whole, by ``event.distance`` in the horizontal plane."""
    sim = env.sim
    model, data = sim.model._model, sim.data._data
    hinge = model.joint(env.door.joints[0]).id
    qadr, dadr = env.hinge_qpos_addr, model.jnt_dofadr[hinge]
    geoms = _root_geoms(sim, env.door.root_body)
    before_contacts = _contacts(sim, geoms)
    before = np.array(env._handle_xpos)
    radius = float(np.linalg.norm(before[:2] - data.xanchor[hinge][:2]))
    angle = float(data.qpos[qadr])
    if angle * radius >= event.distance:
        qvel = float(data.qvel[dadr])
        data.qpos[qadr] = angle - event.distance / radius
        data.qvel[dadr] = 0.0
        sim.forward()
        if _penetrates(sim, geoms, before_contacts):
            data.qpos[qadr], data.qvel[dadr] = angle, qvel
            sim.forward()
            return _skip(event, "pushing the door back would run it into something")
        event.status, event.kind = "applied", "hinge"
        event.before, event.after = before, np.array(env._handle_xpos)
        return None
    body = model.body(env.door.root_body).id
    origin = np.array(model.body_pos[body])
    table = np.asarray(env.table_offset, dtype=np.float64)
    (x_lo, x_hi), (y_lo, y_hi) = DOOR_AREA
    for direction in _directions(event.angle):
        target = origin.copy()
        target[:2] += event.distance * direction
        rel = target[:2] - table[:2]
        if not (x_lo <= rel[0] <= x_hi and y_lo <= rel[1] <= y_hi):
            continue
        model.body_pos[body] = target
        sim.forward()
        if _penetrates(sim, geoms, before_contacts):
            continue
        event.status, event.kind = "applied", "frame"
        event.before, event.after = before, np.array(env._handle_xpos)
        return None
    model.body_pos[body] = origin
    sim.forward()
    return _skip(event, "no direction keeps the door in its area without hitting the robot")


_APPLY: dict[str, Callable[[Any, PerturbationEvent], None]] = {
    "Lift": displace_lift_cube,
    "Stack": displace_stack_base,
    "PickPlaceCan": displace_can,
    "Door": push_door,
}


def apply_perturbation(task: str | int | TaskSpec, env, event: PerturbationEvent) -> bool:
    """Apply ``event`` to the raw robosuite ``env`` of ``task`` now; return whether it moved
    something (``event.status`` says ``"applied"`` or ``"skipped"``, ``event.reason`` why)."""
    env.sim.forward()  # positions and contacts of the current state (robosuite's lag a substep)
    _APPLY[get_task(task).name](env, event)
    return event.applied


assert set(_APPLY) == set(DEFAULT_PERTURBATIONS), "every perturbation needs a default"
