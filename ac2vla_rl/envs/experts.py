"""Scripted experts for the registered tasks, as TorchRL policies.

:class:`ScriptedExpert` reads the privileged ``object_state`` and ``proprio`` observations and
writes OSC_POSE ``action`` s (see :class:`~ac2vla_rl.envs.RobosuiteWrapper`). It keeps **no
per-episode Python state**: every step, the phase (:class:`Phase`) is inferred from the geometry
of that step's observation ("fingers closed on the cube, so lift it"), so one expert instance
drives any number of envs (a :class:`~torchrl.envs.ParallelEnv`, a multi-process collector) and
any number of episodes. When an attempt fails (the cube slips out, say), the inferred phase falls
back to an earlier one and the expert tries again.

Noise (``noise > 0``) makes demonstrations differ: per-episode offsets of the waypoints (grasp
point, heights, speed, yaw, place point), drawn at reset by the :class:`ExpertNoise` transform
and carried in the tensordict under ``"expert_noise"``, plus a small per-step action noise drawn
from a hash of the step's observation. Both are deterministic given the env seed and the
expert's ``seed``, whatever the number of envs or processes.

Examples:
    >>> import torch
    >>> from ac2vla_rl.envs import RobosuiteEnv
    >>> from ac2vla_rl.envs.experts import ScriptedExpert
    >>> env = RobosuiteEnv("Lift", pixels=False)
    >>> _ = env.set_seed(0)
    >>> td = env.rollout(150, ScriptedExpert("Lift"), break_when_any_done=True)
    >>> bool(td["next", "success"].any())
    True
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from ac2vla_rl.envs.tasks import TASKS, TaskSpec, get_task

__all__ = [
    "NOISE_DIM",
    "NOISE_KEY",
    "PHASE_KEY",
    "ExpertNoise",
    "Phase",
    "ScriptedExpert",
    "make_expert_env",
]

#: Key of the per-episode noise vector drawn by :class:`ExpertNoise`.
NOISE_KEY = "expert_noise"
#: Key of the phase (a :class:`Phase` value, int64 ``[1]``) the expert writes with the action.
PHASE_KEY = "expert_phase"
#: Length of the per-episode noise vector (standard normal draws).
NOISE_DIM = 8

# OSC_POSE scaling of robosuite's default Panda controller: action 1 = 5 cm / 0.5 rad.
_POS_SCALE = 0.05
_ROT_SCALE = 0.5
# Gripper orientation pointing straight down with its x axis along world x (robosuite's
# ``robot0_eef_quat`` frame at the initial pose); the fingers close along this frame's y axis.
_DOWN = np.diag([1.0, -1.0, -1.0])
_OPEN, _CLOSE = -1.0, 1.0
_FULLY_OPEN_WIDTH = 0.075  # finger-joint width above which the gripper counts as open


class Phase(IntEnum):
    """The phases of the scripted experts, as written to ``"expert_phase"``.

    Examples:
        >>> from ac2vla_rl.envs.experts import Phase
        >>> Phase(3).name, int(Phase.PULL)
        ('LIFT', 8)
    """

    #: move (gripper open) above the grasp point and turn the gripper to face the object.
    APPROACH = 0
    #: go straight down to the grasp point, gripper open.
    DESCEND = 1
    #: close the fingers in place.
    GRASP = 2
    #: raise the held object.
    LIFT = 3
    #: carry the held object above its goal.
    MOVE = 4
    #: lower the held object onto its goal.
    LOWER = 5
    #: open the fingers to let the object go.
    RELEASE = 6
    #: move up, gripper open (away from a placed object, or clear of the scene before an
    #: approach).
    RETREAT = 7
    #: Door: pull the grasped handle along the door's arc.
    PULL = 8


# --------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------
def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion in robosuite's ``(x, y, z, w)`` order."""
    x, y, z, w = q / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-6:
        return axis / 2.0
    if math.pi - angle < 1e-4:  # near 180 degrees: axis from the symmetric part
        col = np.argmax(np.diag(rot))
        v = rot[:, col] + np.eye(3)[col]
        return v / np.linalg.norm(v) * angle
    return axis / (2.0 * math.sin(angle)) * angle


def _wrap(angle: float, period: float = 2 * math.pi) -> float:
    """``angle`` wrapped into ``[-period / 2, period / 2)``."""
    return (angle + period / 2.0) % period - period / 2.0


def _yaw(rot: np.ndarray) -> float:
    """Heading of a frame's x axis in the world's xy plane."""
    return math.atan2(rot[1, 0], rot[0, 0])


def _closest_yaw(current: float, target: float, period: float) -> float:
    """The yaw equal to ``target`` modulo ``period`` closest to ``current`` (smallest turn)."""
    return current + _wrap(target - current, period)


# --------------------------------------------------------------------------------------------
# observations, noise and commands
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Obs:
    """One env's observation, parsed."""

    eef: np.ndarray  # gripper (grip site) position, world frame
    rot: np.ndarray  # gripper orientation (robosuite's eef_quat frame)
    width: float  # finger joint width (0 closed, about 0.08 fully open)
    state: np.ndarray  # object_state

    @property
    def yaw(self) -> float:
        return _yaw(self.rot)

    @classmethod
    def parse(cls, proprio: np.ndarray, object_state: np.ndarray) -> _Obs:
        return cls(
            eef=proprio[0:3].astype(np.float64),
            rot=_quat_to_mat(proprio[3:7].astype(np.float64)),
            width=float(proprio[7] - proprio[8]),
            state=object_state.astype(np.float64),
        )


@dataclass(frozen=True)
class _Noise:
    """Per-episode waypoint offsets, from a standard-normal vector scaled by ``noise``."""

    grasp: np.ndarray  # grasp point offset (m), xyz
    hover: float  # approach height offset (m)
    speed: float  # speed multiplier
    yaw: float  # grasp yaw offset (rad)
    place: np.ndarray  # place point offset (m), xy

    @classmethod
    def from_vector(cls, vec: np.ndarray | None, scale: float) -> _Noise:
        if vec is None or scale == 0.0:
            vec = np.zeros(NOISE_DIM)
        v = np.clip(np.asarray(vec, dtype=np.float64), -2.5, 2.5) * scale
        return cls(
            grasp=np.array([0.004 * v[0], 0.004 * v[1], 0.003 * v[2]]),
            hover=0.02 * v[3],
            speed=1.0 + 0.15 * math.tanh(v[4]),
            yaw=math.radians(3.0) * v[5],
            place=np.array([0.01 * v[6], 0.01 * v[7]]),
        )


@dataclass(frozen=True)
class _Command:
    """What a planner asks for: a gripper pose, a gripper command and a speed limit."""

    phase: Phase
    pos: np.ndarray  # target grip-site position
    yaw: float  # target heading of the gripper x axis (gripper pointing down)
    grip: float  # -1 open, +1 close
    speed: float = 1.0  # max position action norm (1 = 5 cm per step)
    rot: np.ndarray | None = None  # full target orientation, overrides ``yaw`` when given

    def target_rot(self) -> np.ndarray:
        return _rotz(self.yaw) @ _DOWN if self.rot is None else self.rot


def _to_action(cmd: _Command, obs: _Obs, noise: _Noise) -> np.ndarray:
    """OSC_POSE action driving the gripper toward ``cmd`` (a saturated P controller)."""
    pos = (cmd.pos - obs.eef) / _POS_SCALE
    speed = cmd.speed * noise.speed
    norm = float(np.linalg.norm(pos))
    if norm > speed:
        pos *= speed / norm
    rot = _rotvec(cmd.target_rot() @ obs.rot.T) / _ROT_SCALE
    peak = float(np.abs(rot).max())
    if peak > 1.0:  # scale (not clip) so the rotation axis is kept
        rot /= peak
    return np.concatenate([np.clip(pos, -1.0, 1.0), rot, [cmd.grip]])


# --------------------------------------------------------------------------------------------
# shared skills
# --------------------------------------------------------------------------------------------
def _between_fingers(obs: _Obs, point: np.ndarray, xy_tol: float, z_tol: float) -> bool:
    d = point - obs.eef
    return bool(np.linalg.norm(d[:2]) < xy_tol and abs(d[2]) < z_tol)


def _holding(obs: _Obs, point: np.ndarray, max_width: float, z_tol: float = 0.025) -> bool:
    """The fingers are closed (to at most ``max_width``) around ``point``."""
    return 0.005 < obs.width < max_width and _between_fingers(obs, point, 0.025, z_tol)


def _cube_yaw(quat: np.ndarray, gripper_yaw: float, obstacle: np.ndarray | None = None) -> float:
    """Gripper heading facing a cube's sides with the least turn (a cube repeats every 90°).

    With an ``obstacle`` (xy offset from the cube to something nearby, such as Stack's other
    cube), the fingers, which open sideways to the gripper heading, are kept from opening
    toward it: of the two face-aligned headings (modulo 180°), the one closer to the obstacle's
    direction wins, even when it is the larger turn.
    """
    face = _yaw(_quat_to_mat(quat))
    if obstacle is None or np.linalg.norm(obstacle) > 0.12:
        return _closest_yaw(gripper_yaw, face, math.pi / 2.0)
    toward = math.atan2(obstacle[1], obstacle[0])
    options = [_closest_yaw(gripper_yaw, face + k * math.pi / 2.0, math.pi) for k in (0, 1)]
    return min(options, key=lambda y: abs(math.sin(y - toward)))


def _reach_and_grasp(
    obs: _Obs,
    grasp: np.ndarray,
    yaw: float,
    hover: float,
    *,
    grasp_tol: float = 0.006,
    yaw_tol: float = 0.08,
    closing_tol: tuple[float, float] = (0.02, 0.02),
) -> _Command:
    """APPROACH / RETREAT / DESCEND / GRASP toward a grasp point (the object is not held).

    ``hover`` is the approach height above the grasp point. Once the fingers started closing
    around the grasp point (``closing_tol``) the expert keeps closing, so that the object
    shifting a little under the fingers does not reopen them.
    """
    d = grasp - obs.eef
    dxy = float(np.linalg.norm(d[:2]))
    yaw_err = abs(_wrap(yaw - obs.yaw))
    closing = obs.width < _FULLY_OPEN_WIDTH - 0.01
    if dxy < grasp_tol and abs(d[2]) < grasp_tol and yaw_err < yaw_tol:
        return _Command(Phase.GRASP, obs.eef.copy(), yaw, _CLOSE)
    if closing and dxy < closing_tol[0] and abs(d[2]) < closing_tol[1]:
        return _Command(Phase.GRASP, obs.eef.copy(), yaw, _CLOSE)
    above = grasp + np.array([0.0, 0.0, hover])
    if dxy < 0.01 and yaw_err < 2 * yaw_tol:
        if obs.width < _FULLY_OPEN_WIDTH - 0.01 and obs.eef[2] > grasp[2] + 0.02:
            # wait for the fingers to open before going down
            return _Command(Phase.DESCEND, obs.eef.copy(), yaw, _OPEN, 0.5)
        return _Command(Phase.DESCEND, grasp, yaw, _OPEN, 0.5)
    if dxy > 0.02 and obs.eef[2] < grasp[2] + 0.5 * hover:
        # too low to move sideways without sweeping the object: go up first
        target = obs.eef.copy()
        target[2] = grasp[2] + hover
        return _Command(Phase.RETREAT, target, yaw, _OPEN)
    return _Command(Phase.APPROACH, above, yaw, _OPEN)


def _carry_to(
    obs: _Obs,
    held: np.ndarray,
    goal: np.ndarray,
    carry_z: float,
    release_dz: float,
    yaw: float,
    *,
    xy_tol: float = 0.008,
    push: float = 0.01,
) -> _Command:
    """LIFT / MOVE / LOWER / RELEASE: bring the held object's reference point to ``goal``.

    ``held`` and ``goal`` are positions of the held object's reference point; ``carry_z`` is
    the height to carry it at; the fingers open once it is within ``release_dz`` above the
    goal. Lowering aims ``push`` below the goal.
    """
    offset = obs.eef - held  # where the gripper is relative to the held object
    e = goal - held
    exy = float(np.linalg.norm(e[:2]))
    low = held[2] < carry_z - 0.02
    # below the carry height the held object is either being lifted (far from the goal) or
    # lowered onto it: a looser xy tolerance keeps a lowering object from going back up
    if exy > (3.0 * xy_tol if low else xy_tol):
        if low:
            target = obs.eef.copy()
            target[2] = carry_z + offset[2]
            return _Command(Phase.LIFT, target, yaw, _CLOSE)
        target = np.array([goal[0], goal[1], carry_z]) + offset
        return _Command(Phase.MOVE, target, yaw, _CLOSE, 1.0 if exy > 0.05 else 0.5)
    if held[2] - goal[2] > release_dz:
        # aim a little below the goal so that the last centimetres do not crawl
        target = goal + offset - np.array([0.0, 0.0, push])
        return _Command(Phase.LOWER, target, yaw, _CLOSE, 0.4)
    return _Command(Phase.RELEASE, obs.eef.copy(), yaw, _OPEN)


def _retreat(obs: _Obs, height: float = 0.1) -> _Command:
    target = obs.eef.copy()
    target[2] += height
    return _Command(Phase.RETREAT, target, obs.yaw, _OPEN)


# --------------------------------------------------------------------------------------------
# per-task planners: (observation, noise) -> command
# --------------------------------------------------------------------------------------------
_TABLE_Z = 0.8  # robosuite's table top for Lift/Stack (table_offset z)
_CUBE_HALF = 0.02  # smallest cube half-size (Lift: 0.020-0.022; Stack: A 0.02, B 0.025)
_CUBE_B_HALF = 0.025


def _plan_lift(obs: _Obs, noise: _Noise) -> _Command:
    cube, quat = obs.state[0:3], obs.state[3:7]
    yaw = _cube_yaw(quat, obs.yaw) + noise.yaw
    if _holding(obs, cube, max_width=2 * 0.022 + 0.004):
        target = obs.eef.copy()
        target[2] = _TABLE_Z + 0.20
        return _Command(Phase.LIFT, target, yaw, _CLOSE)
    grasp = cube + noise.grasp
    return _reach_and_grasp(obs, grasp, yaw, 0.08 + noise.hover)


def _plan_stack(obs: _Obs, noise: _Noise) -> _Command:
    cube_a, quat_a, cube_b = obs.state[0:3], obs.state[3:7], obs.state[7:10]
    # cube A resting on B: its centre sits a cube-A plus a cube-B half-size above B's centre
    on_b = cube_b + np.array([0.0, 0.0, _CUBE_HALF + _CUBE_B_HALF])
    on_b[:2] += np.clip(noise.place, -0.004, 0.004)
    if _holding(obs, cube_a, max_width=2 * _CUBE_HALF + 0.006):
        yaw = _cube_yaw(quat_a, obs.yaw)  # keep the grasp's heading
        carry_z = on_b[2] + 0.05
        return _carry_to(obs, cube_a, on_b, carry_z, 0.008, yaw)
    placed = np.linalg.norm(cube_a[:2] - cube_b[:2]) < 0.02 and abs(cube_a[2] - on_b[2]) < 0.01
    if placed:
        return _retreat(obs)
    # fingers open away from cube B when it is close
    yaw = _cube_yaw(quat_a, obs.yaw, obstacle=cube_b[:2] - cube_a[:2]) + noise.yaw
    grasp = cube_a + noise.grasp
    return _reach_and_grasp(obs, grasp, yaw, 0.08 + noise.hover)


# PickPlaceCan: robosuite's bin 2 (the goal bin) and the can's quarter of it.
_BIN2 = np.array([0.1, 0.28, 0.8])
_BIN2_HALF = np.array([0.195, 0.245])  # half of the bins arena's table_full_size xy
# The can's quarter (bin id 3) spans x in [0.1, 0.295], y in [0.28, 0.525]; its centre is out
# of the Panda's reach at low heights, so aim near the quarter's corner closest to the robot.
_CAN_GOAL_XY = _BIN2[:2] + np.array([0.035, 0.055])
_CAN_REST_Z = 0.86
_CAN_CARRY_Z = 1.0  # can body height while carried (its bottom clears the bins' walls)  # can body z when it stands on a bin floor
_CAN_GRASP_DZ = 0.015  # grasp a little above the can's body origin


def _can_in_goal(can: np.ndarray) -> bool:
    lo, hi = _BIN2[:2], _BIN2[:2] + _BIN2_HALF
    return bool(np.all(can[:2] > lo + 0.01) and np.all(can[:2] < hi - 0.01) and can[2] < 0.9)


def _plan_pick_place_can(obs: _Obs, noise: _Noise) -> _Command:
    can = obs.state[7:10]
    yaw = _closest_yaw(obs.yaw, 0.0, math.pi) + noise.yaw  # a can is round: any heading
    grasp_point = can + np.array([0.0, 0.0, _CAN_GRASP_DZ])
    if _holding(obs, grasp_point, max_width=0.05 + 0.006, z_tol=0.03):
        goal = np.array([*(_CAN_GOAL_XY + 0.8 * noise.place), _CAN_REST_Z])
        # the can is dropped from a few centimetres (the arm is near its reach down there)
        return _carry_to(
            obs, can, goal, carry_z=_CAN_CARRY_Z, release_dz=0.045, yaw=yaw, xy_tol=0.02, push=0.02
        )
    if _can_in_goal(can):
        return _retreat(obs)
    return _reach_and_grasp(obs, grasp_point + noise.grasp, yaw, 0.10 + noise.hover)


# Door (robosuite's door.xml): positions in the door body's frame (x along the panel, -y
# toward the robot). The handle is a bar 10 cm in front of the panel, too close to it for the
# Panda hand to grasp it from above; the expert turns the gripper horizontal, pointing at the
# panel with the fingers closing vertically, grasps the bar from the front and pulls it along
# the door's arc.
_HANDLE_IN_DOOR = np.array([-0.05, -0.10])  # handle site (latch + site offsets), xy
_HINGE_IN_DOOR = np.array([0.255, 0.0])
_BAR_HALF_HEIGHT = 0.02
_PREGRASP = 0.08  # pre-grasp distance in front of the bar
_PULL_STEP = 0.12  # rad: the pull target leads the gripper by this angle about the hinge


def _door_frame(door: np.ndarray, handle: np.ndarray) -> tuple[float, np.ndarray]:
    """Door heading (its x axis, along the panel) and hinge position in the world's xy plane."""
    v = handle[:2] - door[:2]
    heading = math.atan2(v[1], v[0]) - math.atan2(_HANDLE_IN_DOOR[1], _HANDLE_IN_DOOR[0])
    c, s = math.cos(heading), math.sin(heading)
    hinge = door[:2] + np.array([c * _HINGE_IN_DOOR[0], s * _HINGE_IN_DOOR[0]])
    return heading, hinge


def _facing(toward: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Gripper orientation pointing along ``toward`` (horizontal) with the fingers closing
    vertically; of the two such orientations, the one closer to ``current``."""
    best, best_angle = None, math.inf
    for up in (1.0, -1.0):
        y = np.array([0.0, 0.0, up])
        rot = np.stack([np.cross(y, toward), y, toward], axis=1)
        angle = float(np.linalg.norm(_rotvec(rot @ current.T)))
        if angle < best_angle:
            best, best_angle = rot, angle
    return best


def _plan_door(obs: _Obs, noise: _Noise) -> _Command:
    door, handle = obs.state[0:3], obs.state[3:6]
    heading, hinge = _door_frame(door, handle)
    along = np.array([math.cos(heading), math.sin(heading), 0.0])  # along the panel
    toward = np.array([-math.sin(heading), math.cos(heading), 0.0])  # toward the panel
    rot = _rotz(noise.yaw) @ _facing(toward, obs.rot)
    grasp = handle + along * 2.0 * noise.grasp[0] + np.array([0.0, 0.0, noise.grasp[2]])
    rel = obs.eef - grasp
    depth, side, dz = float(rel @ toward), float(rel @ along), float(rel[2])
    rot_err = float(np.linalg.norm(_rotvec(rot @ obs.rot.T)))
    closing = obs.width < _FULLY_OPEN_WIDTH - 0.01
    if 0.005 < obs.width < 2 * _BAR_HALF_HEIGHT + 0.008 and max(abs(depth), abs(side)) < 0.03:
        if abs(dz) < 0.02:
            # holding the bar: turn the gripper about the hinge (the door opens
            # counter-clockwise seen from above)
            radius = obs.eef[:2] - hinge
            c, s = math.cos(_PULL_STEP), math.sin(_PULL_STEP)
            target = obs.eef.copy()
            target[:2] = hinge + np.array(
                [c * radius[0] - s * radius[1], s * radius[0] + c * radius[1]]
            )
            target[2] = grasp[2]
            return _Command(Phase.PULL, target, 0.0, _CLOSE, 0.6, _rotz(_PULL_STEP) @ rot)
    at_grasp = max(abs(depth), abs(side), abs(dz)) < 0.008 and rot_err < 0.1
    if at_grasp or (closing and max(abs(depth), abs(side), abs(dz)) < 0.02):
        return _Command(Phase.GRASP, obs.eef.copy(), 0.0, _CLOSE, rot=rot)
    in_line = max(abs(side), abs(dz)) < 0.01 and rot_err < 0.15 and depth < 0.01
    if in_line and obs.width > _FULLY_OPEN_WIDTH - 0.01:
        return _Command(Phase.DESCEND, grasp, 0.0, _OPEN, 0.4, rot)  # straight at the bar
    pregrasp = grasp - toward * (_PREGRASP + noise.hover)
    if depth > -0.04 and not in_line:
        # beside or behind the bar's front: back off toward the robot before lining up
        return _Command(Phase.RETREAT, obs.eef - toward * 0.05, 0.0, _OPEN, 0.5, rot)
    if rot_err > 0.5:
        # turn the gripper horizontal before moving: turning on the way can run the wrist into
        # its joint limit when the door stands close to the robot
        return _Command(Phase.APPROACH, obs.eef.copy(), 0.0, _OPEN, rot=rot)
    return _Command(Phase.APPROACH, pregrasp, 0.0, _OPEN, rot=rot)


_PLANNERS: dict[str, Callable[[_Obs, _Noise], _Command]] = {
    "Lift": _plan_lift,
    "Stack": _plan_stack,
    "PickPlaceCan": _plan_pick_place_can,
    "Door": _plan_door,
}


# --------------------------------------------------------------------------------------------
# noise
# --------------------------------------------------------------------------------------------
def _hash_rng(*arrays: np.ndarray, seed: int) -> np.random.Generator:
    """A numpy generator seeded by a hash of ``arrays``' bytes and ``seed``."""
    h = hashlib.blake2b(digest_size=16)
    h.update(int(seed).to_bytes(8, "little", signed=True))
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return np.random.default_rng(int.from_bytes(h.digest(), "little"))


class ExpertNoise(Transform):
    """Draws the expert's per-episode noise vector at each reset and carries it over steps.

    Writes ``"expert_noise"`` (float32 ``[NOISE_DIM]``, standard normal) at reset, drawn from a
    hash of the reset observation (``object_state`` and ``proprio``) and ``seed``: seeded envs
    give the same noise whatever process they run in. Steps copy it forward unchanged. Works
    on single and batched envs (only the envs being reset get new noise).

    Args:
        seed: mixed into the hash; different seeds give different noise for the same episode.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from ac2vla_rl.envs import RobosuiteEnv
        >>> from ac2vla_rl.envs.experts import ExpertNoise
        >>> env = TransformedEnv(RobosuiteEnv("Lift", pixels=False), ExpertNoise(seed=0))
        >>> env.reset()["expert_noise"].shape
        torch.Size([8])
    """

    def __init__(self, seed: int | None = 0):
        super().__init__(in_keys=[], out_keys=[NOISE_KEY])
        self.seed = 0 if seed is None else int(seed)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[NOISE_KEY] = Unbounded(
            shape=(*observation_spec.shape, NOISE_DIM),
            dtype=torch.float32,
            device=observation_spec.device,
        )
        return observation_spec

    def _draw(self, td: TensorDictBase) -> torch.Tensor:
        state = td.get("object_state").detach().cpu().reshape(-1, td.get("object_state").shape[-1])
        proprio = td.get("proprio").detach().cpu().reshape(-1, td.get("proprio").shape[-1])
        rows = [
            _hash_rng(s.numpy(), p.numpy(), seed=self.seed).standard_normal(NOISE_DIM)
            for s, p in zip(state, proprio, strict=True)
        ]
        out = torch.as_tensor(np.stack(rows), dtype=torch.float32)
        return out.reshape(*td.batch_size, NOISE_DIM).to(td.device)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        new = self._draw(tensordict_reset)
        reset = None
        if tensordict is not None and tensordict_reset.batch_dims:
            reset = tensordict.get("_reset", None)
        old = tensordict.get(NOISE_KEY, None) if tensordict is not None else None
        if reset is not None and old is not None:
            mask = reset.reshape(*tensordict_reset.batch_size, -1).any(-1, keepdim=True)
            new = torch.where(mask, new, old)
        tensordict_reset.set(NOISE_KEY, new)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(NOISE_KEY, tensordict.get(NOISE_KEY))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


# --------------------------------------------------------------------------------------------
# the policy
# --------------------------------------------------------------------------------------------
class ScriptedExpert(TensorDictModuleBase):
    """A scripted expert policy for the registered tasks, reading privileged state.

    A TensorDict module: reads ``object_state``, ``proprio``, ``task_id`` (and
    ``"expert_noise"`` when ``noise > 0``) and writes ``action`` (float32 ``[7]``) and
    ``"expert_phase"`` (int64 ``[1]``, a :class:`Phase`). Any batch shape works: each env is
    planned from its own observation, with no state kept between calls.

    Args:
        task: the task it plays (name, id or :class:`~ac2vla_rl.envs.TaskSpec`); ``None``
            plays whichever registered task each env's ``task_id`` names.
        noise: noise scale, ``0`` for the deterministic expert; ``1`` gives waypoint offsets of
            a few millimetres to a few centimetres and about 5% action noise. Needs the env to
            carry ``"expert_noise"`` (:meth:`noise_transform`, :func:`make_expert_env`).
        seed: seed of the noise (see :class:`ExpertNoise`); ``None`` means ``0``.

    Raises:
        ValueError: ``noise < 0``; at call time, a ``task_id`` other than ``task``.
        KeyError: unknown task; at call time, ``noise > 0`` and no ``"expert_noise"`` entry.

    Examples:
        >>> from ac2vla_rl.envs.experts import ScriptedExpert, make_expert_env
        >>> expert = ScriptedExpert("Door", noise=0.5, seed=1)
        >>> env = make_expert_env("Door", seed=1, pixels=False)
        >>> _ = env.set_seed(3)
        >>> td = env.rollout(200, expert, break_when_any_done=True)
        >>> td["action"].shape[-1], bool(td["next", "success"][-1])
        (7, True)
    """

    def __init__(
        self, task: str | int | TaskSpec | None = None, noise: float = 0.0, seed: int | None = None
    ):
        super().__init__()
        if not noise >= 0.0:
            raise ValueError(f"noise must be >= 0, got {noise!r}")
        # the name, not the TaskSpec: TaskSpec holds closures, and the expert is pickled to
        # collector workers
        self.task: str | None = None if task is None else get_task(task).name
        self.noise = float(noise)
        self.seed = 0 if seed is None else int(seed)
        self.in_keys = ["object_state", "proprio", "task_id"] + (
            [NOISE_KEY] if self.noise > 0 else []
        )
        self.out_keys = ["action", PHASE_KEY]

    def noise_transform(self) -> ExpertNoise:
        """The :class:`ExpertNoise` transform (with this expert's seed) to append to the env."""
        return ExpertNoise(self.seed)

    def plan(
        self, proprio: np.ndarray, object_state: np.ndarray, task: str, noise: np.ndarray | None
    ) -> tuple[np.ndarray, Phase]:
        """One env's action and phase from its (unbatched) numpy observation.

        Examples:
            >>> from ac2vla_rl.envs import RobosuiteEnv
            >>> from ac2vla_rl.envs.experts import Phase, ScriptedExpert
            >>> td = RobosuiteEnv("Lift", pixels=False).reset()
            >>> action, phase = ScriptedExpert("Lift").plan(
            ...     td["proprio"].numpy(), td["object_state"].numpy(), "Lift", None)
            >>> phase
            <Phase.APPROACH: 0>
        """
        obs = _Obs.parse(proprio, object_state)
        episode_noise = _Noise.from_vector(noise, self.noise)
        cmd = _PLANNERS[task](obs, episode_noise)
        action = _to_action(cmd, obs, episode_noise)
        if self.noise > 0:
            jitter = _hash_rng(proprio, object_state, seed=self.seed).standard_normal(7)
            action[:6] += 0.05 * self.noise * jitter[:6]
        return np.clip(action, -1.0, 1.0).astype(np.float32), cmd.phase

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proprio = tensordict.get("proprio")
        batch = proprio.shape[:-1]
        p = proprio.detach().cpu().reshape(-1, proprio.shape[-1]).numpy()
        s = tensordict.get("object_state").detach().cpu()
        s = s.reshape(-1, s.shape[-1]).numpy()
        ids = tensordict.get("task_id").detach().cpu().reshape(-1).tolist()
        noise = None
        if self.noise > 0:
            if NOISE_KEY not in tensordict.keys():
                raise KeyError(
                    f"ScriptedExpert(noise={self.noise}) reads the per-episode noise "
                    f"{NOISE_KEY!r}, which the tensordict lacks: append "
                    "expert.noise_transform() to the env (or build it with make_expert_env)"
                )
            noise = tensordict.get(NOISE_KEY).detach().cpu().reshape(-1, NOISE_DIM).numpy()
        actions, phases = [], []
        for i, task_id in enumerate(ids):
            name = get_task(int(task_id)).name
            if self.task is not None and name != self.task:
                raise ValueError(
                    f"ScriptedExpert({self.task!r}) got an observation of task {name!r} "
                    f"(task_id {task_id}); build ScriptedExpert(None) to play any task"
                )
            action, phase = self.plan(p[i], s[i], name, None if noise is None else noise[i])
            actions.append(action)
            phases.append(int(phase))
        device = proprio.device
        tensordict.set(
            "action", torch.as_tensor(np.stack(actions), device=device).reshape(*batch, 7)
        )
        tensordict.set(
            PHASE_KEY,
            torch.as_tensor(phases, dtype=torch.int64, device=device).reshape(*batch, 1),
        )
        return tensordict


def make_expert_env(task: str | int | TaskSpec, *, seed: int | None = 0, **env_kwargs):
    """A task's env with :class:`ExpertNoise` appended (what a noisy :class:`ScriptedExpert` needs).

    ``env_kwargs`` go to :class:`~ac2vla_rl.envs.RobosuiteEnv` (``num_workers > 1`` gives a
    transformed :class:`~torchrl.envs.ParallelEnv`).

    Examples:
        >>> from ac2vla_rl.envs.experts import make_expert_env
        >>> env = make_expert_env("Lift", seed=0, pixels=False)
        >>> sorted(k for k in env.reset().keys() if k.startswith("expert"))
        ['expert_noise']
    """
    from ac2vla_rl.envs.robosuite_env import RobosuiteEnv

    return TransformedEnv(RobosuiteEnv(task, **env_kwargs), ExpertNoise(seed))


assert set(_PLANNERS) == set(TASKS), "every registered task needs a planner"
