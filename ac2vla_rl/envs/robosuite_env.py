"""Robosuite manipulation tasks as TorchRL environments.

:class:`RobosuiteWrapper` wraps an already built robosuite env the way TorchRL wraps simulators
(``_EnvWrapper``: ``_build_env``, ``_make_specs``, ``_reset``, ``_step``, ``_set_seed``);
:class:`RobosuiteEnv` builds one from a registered task name and returns a
:class:`~torchrl.envs.ParallelEnv` when ``num_workers > 1``.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Iterator
from functools import partial
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import ParallelEnv
from torchrl.envs.common import _EnvPostInit, _EnvWrapper

from ac2vla_rl.envs.perturbation import (
    Perturbation,
    PerturbationEvent,
    apply_perturbation,
    plan_perturbation,
    resolve_perturbation,
)
from ac2vla_rl.envs.rendering import (
    EGL_HELP,
    _egl_get_current_context,
    apply_fast_render,
    ensure_gl_backend,
)
from ac2vla_rl.envs.tasks import PLACEMENTS, TASKS, TaskSpec, get_task, task_names

ensure_gl_backend()

__all__ = [
    "IMAGE_SIZE_RANGE",
    "build_robosuite_env",
    "PROPRIO_KEYS",
    "RobosuiteEnv",
    "RobosuiteWrapper",
    "make_env",
    "physics_instability",
]

logger = logging.getLogger(__name__)

#: Accepted ``image_size`` values (inclusive).
IMAGE_SIZE_RANGE = (16, 512)
#: robosuite observables concatenated, in order, into ``proprio``.
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
WRIST_CAMERA = "robot0_eye_in_hand"
#: robosuite observables the env reads into its state entries (checked for NaN/inf every step)
STATE_KEYS = (*PROPRIO_KEYS, "object-state")


def _below_error(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.ERROR


def _quiet_robosuite() -> None:
    """Keep robosuite's errors, drop its info and warnings.

    robosuite logs a warning per unused controller part on every env build, and warnings about
    optional packages (robosuite_models, mink) and private macro files on import. A filter on
    its logger (robosuite resets the logger's *level* when imported; filters stay).
    """
    logger = logging.getLogger("robosuite_logs")
    if _below_error not in logger.filters:
        logger.addFilter(_below_error)


_quiet_robosuite()


@contextlib.contextmanager
def _numpy_global_seed(seed: int) -> Iterator[None]:
    """Run a block with numpy's *global* RNG seeded, then restore its state.

    robosuite 1.5.1 draws object placements and robot initial-joint noise from ``np.random``;
    seeding it only around our resets makes every env reproducible on its own, whatever other
    envs or user code in the same process do with the global RNG.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


class RobosuiteWrapper(_EnvWrapper):
    """A robosuite manipulation env as a TorchRL env with the project's observation keys.

    Keys (per env; see ``docs/design.md``):

    - out, observation: ``pixels`` uint8 ``[3, H, W]`` (the ``camera``'s view, right side up;
      only when ``pixels=True``), ``pixels_wrist`` uint8 ``[3, H, W]`` (when ``wrist_camera``),
      ``proprio`` float32 ``[P]`` (eef position, eef quaternion, gripper joint positions),
      ``object_state`` float32 (robosuite's privileged ``object-state``, for scripted experts),
      ``task_id`` int64 ``[1]``, ``success`` bool ``[1]``; with ``perturb``, also
      ``perturbed`` bool ``[1]`` (True on the output of the step at which the object was
      displaced, False elsewhere and at reset; absent without ``perturb``);
    - out: ``reward`` float32 ``[1]`` (robosuite's), ``done``, ``terminated`` (success, when
      ``terminate_on_success``), ``truncated`` (``horizon`` reached, or the physics blew up:
      a MuJoCo instability warning or NaN/inf in the state, logged as a warning on the
      ``ac2vla_rl.envs.robosuite_env`` logger and counted in ``unstable_episodes``; that
      step's reward is 0, its success False and its observation made finite) bool ``[1]``;
    - in: ``action`` float32 ``[A]`` in ``[-1, 1]`` (OSC_POSE deltas and gripper for one arm).

    Args:
        env: a robosuite env built with ``hard_reset=False`` (settings such as fast rendering
            are lost on hard resets). Its ``ignore_done`` is set: the wrapper owns the horizon.

    Keyword Args:
        task: the registered task (name, id or :class:`TaskSpec`) the env runs; gives
            ``task_id``. Defaults to the registered task whose robosuite class matches ``env``.
        pixels: read the camera images (the env must have been built with camera observations).
        camera: the camera read into ``pixels``; the task's camera (``TaskSpec.camera``) when
            ``None``.
        wrist_camera: also read ``robot0_eye_in_hand`` into ``pixels_wrist``.
        horizon: truncation horizon in steps; defaults to the robosuite env's ``horizon``.
        terminate_on_success: end the episode (``terminated``) on the first success.
        fast_render: turn multisampling and reflections off (about 3-4x faster software
            rendering; see :func:`ac2vla_rl.envs.rendering.apply_fast_render`).
        perturb: the perturbed suite's mid-episode object displacement (see
            :mod:`ac2vla_rl.envs.perturbation`): ``None``/``"none"`` (the standard suite),
            ``"default"``, ``"steps=A-B,cm=LO-HI"``, a
            :class:`~ac2vla_rl.envs.perturbation.Perturbation` or a dict. It happens at the
            start of the drawn step, before that step's action is applied; what happened is in
            :attr:`last_perturbation`.
        device: device of the output tensordicts.

    Attributes:
        perturbation: the resolved :class:`~ac2vla_rl.envs.perturbation.Perturbation`, or None.
        last_perturbation: the current (or last) episode's
            :class:`~ac2vla_rl.envs.perturbation.PerturbationEvent` (drawn at reset: its step,
            distance and direction; then ``"applied"`` with the displacement, or ``"skipped"``
            with the reason), or None without ``perturb``.

    Examples:
        >>> import robosuite
        >>> from robosuite.controllers import load_composite_controller_config
        >>> from ac2vla_rl.envs import RobosuiteWrapper
        >>> raw = robosuite.make("Lift", robots="Panda", has_renderer=False,
        ...     has_offscreen_renderer=False, use_camera_obs=False, hard_reset=False,
        ...     controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"))
        >>> env = RobosuiteWrapper(raw, pixels=False)
        >>> td = env.rollout(3)
        >>> td["next", "proprio"].shape
        torch.Size([3, 9])
    """

    git_url = "https://github.com/ARISE-Initiative/robosuite"
    libname = "robosuite"

    @property
    def lib(self):
        import robosuite

        return robosuite

    def __init__(
        self,
        env=None,
        *,
        task: str | int | TaskSpec | None = None,
        pixels: bool = True,
        camera: str | None = None,
        wrist_camera: bool = False,
        horizon: int | None = None,
        terminate_on_success: bool = True,
        fast_render: bool = True,
        perturb: Perturbation | dict[str, Any] | str | None = None,
        **kwargs,
    ):
        if env is not None:
            kwargs["env"] = env
        self._task_arg = task
        self.pixels = bool(pixels)
        self.camera = camera
        self.wrist_camera = bool(wrist_camera)
        self._horizon_arg = horizon
        self.terminate_on_success = bool(terminate_on_success)
        self.fast_render = bool(fast_render)
        self._perturb_arg = perturb
        self.perturbation: Perturbation | None = None
        self.last_perturbation: PerturbationEvent | None = None
        self._elapsed = 0
        self._rng = np.random.default_rng()
        #: episodes this env ended early because the physics blew up (see physics_instability)
        self.unstable_episodes = 0
        super().__init__(**kwargs)

    # -- _EnvWrapper hooks -------------------------------------------------------------------
    def _check_kwargs(self, kwargs: dict) -> None:
        if "env" not in kwargs:
            raise TypeError(
                "RobosuiteWrapper needs the robosuite env to wrap: RobosuiteWrapper(env)"
            )

    def _build_env(self, env, **kwargs):
        _quiet_robosuite()
        self.task = self._resolve_task(env, self._task_arg)
        self.perturbation = resolve_perturbation(self.task, self._perturb_arg)
        self._task_id = np.array([self.task.task_id], dtype=np.int64)
        if self.camera is None:
            self.camera = self.task.camera
        self.horizon = int(self._horizon_arg if self._horizon_arg is not None else env.horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {self.horizon}")
        env.ignore_done = True  # the wrapper truncates at self.horizon
        if self.pixels:
            cams = list(np.atleast_1d(getattr(env, "camera_names", [])))
            needed = [self.camera] + ([WRIST_CAMERA] if self.wrist_camera else [])
            if not getattr(env, "use_camera_obs", False) or any(c not in cams for c in needed):
                raise ValueError(
                    f"pixels=True needs a robosuite env built with use_camera_obs=True and "
                    f"camera_names including {needed}; it has {cams}"
                )
            if self.fast_render and getattr(env, "has_offscreen_renderer", False):
                env.sim._render_context_offscreen.gl_ctx.make_current()
                apply_fast_render(env.sim)
        return env

    @staticmethod
    def _resolve_task(env, task) -> TaskSpec:
        if task is not None:
            return get_task(task)
        name = type(env).__name__
        for spec in TASKS.values():
            if spec.env_name == name:
                return spec
        raise KeyError(
            f"robosuite env {name!r} is not a registered task; pass task= one of "
            f"{', '.join(task_names())}"
        )

    def _make_specs(self, env) -> None:
        self._render_ctx = env.sim._render_context_offscreen if self.pixels else None
        # this env's EGL context address, compared with the current one before each step
        # (None when not on EGL: then it is made current at every step)
        self._gl_address = None
        if self._render_ctx is not None and _egl_get_current_context() is not None:
            context = getattr(self._render_ctx.gl_ctx, "_context", None)
            self._gl_address = None if context is None else context.address
        self._make_gl_current()
        with _numpy_global_seed(0):  # leave numpy's global RNG as the user had it
            obs = env.reset()
        low, high = env.action_spec
        self._action_shape = torch.Size([len(low)])
        td = self._read_obs(obs)
        observation = Composite(
            proprio=Unbounded(td["proprio"].shape, dtype=torch.float32, device=self.device),
            object_state=Unbounded(
                td["object_state"].shape, dtype=torch.float32, device=self.device
            ),
            task_id=Categorical(len(TASKS), shape=(1,), dtype=torch.int64, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )
        if self.perturbation is not None:
            observation["perturbed"] = Categorical(
                2, shape=(1,), dtype=torch.bool, device=self.device
            )
        for key in ("pixels", "pixels_wrist"):
            if key in td.keys():
                observation[key] = Bounded(
                    0, 255, shape=td[key].shape, dtype=torch.uint8, device=self.device
                )
        self.observation_spec = observation
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32),
            high=torch.as_tensor(high, dtype=torch.float32),
            shape=self._action_shape,
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )

    def _init_env(self) -> None:
        pass  # built and reset in _build_env/_make_specs; seeded by set_seed

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    # -- reading robosuite's observations -----------------------------------------------------
    @staticmethod
    def _read_image(image: np.ndarray) -> torch.Tensor:
        # robosuite renders with OpenGL's bottom-left origin: flip rows, then HWC -> CHW.
        return torch.from_numpy(np.ascontiguousarray(image[::-1].transpose(2, 0, 1)))

    def _read_obs(
        self,
        obs: dict[str, Any],
        success: bool | None = None,
        extra: dict[str, torch.Tensor] | None = None,
    ) -> TensorDict:
        # Few torch calls, each on a NumPy array: after a physics step the caches are cold and
        # every torch call costs tens of microseconds (the wrapper's own work per step is
        # measured by benchmarks/env_overhead.py).
        if success is None:
            success = bool(self._env._check_success())
        out = {
            "proprio": torch.from_numpy(
                np.concatenate([obs[k] for k in PROPRIO_KEYS], dtype=np.float32)
            ),
            "object_state": torch.from_numpy(obs["object-state"].astype(np.float32)),
            "task_id": torch.from_numpy(self._task_id.copy()),
            "success": torch.from_numpy(np.array([success])),
        }
        if self.pixels:
            out["pixels"] = self._read_image(obs[f"{self.camera}_image"])
            if self.wrist_camera:
                out["pixels_wrist"] = self._read_image(obs[f"{WRIST_CAMERA}_image"])
        if extra:
            out.update(extra)
        return TensorDict(out, batch_size=(), device=self.device)

    # -- reset and step -------------------------------------------------------------------
    def _make_gl_current(self) -> None:
        # robosuite renders into whichever GL context is current: with several envs in one
        # process (or after another env was freed) that is not this env's, and images come out
        # garbled. So make ours current, but only when another one is (asking EGL which one
        # is current is cheaper than switching at every step).
        ctx = self._render_ctx
        if ctx is None:
            return
        # without a known EGL address (another back end) the context is made current every time
        if self._gl_address is None or _egl_get_current_context()() != self._gl_address:
            ctx.gl_ctx.make_current()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._make_gl_current()
        # one draw from self._rng per reset, whatever perturb is: the scene is the same with and
        # without the perturbed suite's disturbance, which is drawn from this seed too
        seed = int(self._rng.integers(2**31 - 1))
        with _numpy_global_seed(seed):
            self._env.reset()
        # robosuite computes its sensors in registration order through a per-step cache; on
        # reset, some read the cache before it is filled (PickPlaceCan's can-to-gripper pose
        # comes out as zeros). A second, forced pass reads them all right.
        obs = self._env._get_observations(force_update=True)
        self._elapsed = 0
        extra = None
        if self.perturbation is not None:
            self.last_perturbation = plan_perturbation(self.perturbation, seed)
            extra = {"perturbed": torch.zeros(1, dtype=torch.bool)}
        out = self._read_obs(obs, extra=extra)
        out.update(self.full_done_spec.zero())
        return out

    def _check_action(self, action: torch.Tensor) -> np.ndarray:
        array = action.numpy(force=True) if isinstance(action, torch.Tensor) else None
        if array is None or array.shape != self._action_shape:
            shape = getattr(action, "shape", None)
            raise ValueError(
                f"action has shape {None if shape is None else tuple(shape)}; expected "
                f"{tuple(self._action_shape)} (OSC_POSE position and rotation deltas plus "
                f"gripper, in [-1, 1])"
            )
        if array.dtype.kind != "f":
            raise ValueError(
                f"action has dtype {action.dtype}; expected a floating-point dtype (torch.float32)"
            )
        if not np.isfinite(array).all():
            raise ValueError(
                f"action contains NaN or inf: {array.tolist()}; accepted: finite values "
                "(robosuite's controller clips them to [-1, 1])"
            )
        return array.astype(np.float64)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._check_action(tensordict.get("action"))
        self._make_gl_current()
        perturbed = self._maybe_perturb()
        before = self._instability_counts()
        obs, reward, _, _ = self._env.step(action)
        self._elapsed += 1
        unstable = physics_instability(before, self._instability_counts(), obs)
        if unstable is not None:
            self._end_unstable_episode(unstable, obs)
            reward, success = 0.0, False
        else:
            success = bool(self._env._check_success())
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and (self._elapsed >= self.horizon or unstable is not None)
        extra = {
            "reward": torch.from_numpy(np.array([reward], dtype=np.float32)),
            "terminated": torch.from_numpy(np.array([terminated])),
            "truncated": torch.from_numpy(np.array([truncated])),
            "done": torch.from_numpy(np.array([terminated or truncated])),
        }
        if perturbed is not None:
            extra["perturbed"] = torch.from_numpy(np.array([perturbed]))
        return self._read_obs(obs, success, extra)

    def _maybe_perturb(self) -> bool | None:
        """Apply the episode's disturbance when this step is its step (before the action):
        whether it moved the object, or None without ``perturb``."""
        event = self.last_perturbation
        if self.perturbation is None or event is None:
            return None
        if event.status != "pending" or self._elapsed != event.step:
            return False
        moved = apply_perturbation(self.task, self._env, event)
        if moved:
            logger.debug(
                "%s: object displaced at step %d by %s m (%s)",
                self.task.name,
                event.step,
                np.round(event.displacement, 4).tolist(),
                event.kind,
            )
        return moved

    def _instability_counts(self) -> tuple[int, ...]:
        number = self._env.sim.data._data.warning.number  # [mjNWARNING] counts
        return tuple(int(number[i]) for i in _instability_indices())

    def _end_unstable_episode(self, reason: str, obs: dict[str, Any]) -> None:
        """Log why, count it, and make the observation finite: the episode ends here as
        truncated (the policy never acts on this observation; stored data stays finite)."""
        self.unstable_episodes += 1
        logger.warning(
            "%s: physics unstable at step %d (%s); the episode ends as truncated",
            self.task.name,
            self._elapsed,
            reason,
        )
        for key in STATE_KEYS:
            if key in obs:
                obs[key] = np.nan_to_num(obs[key], nan=0.0, posinf=0.0, neginf=0.0)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # TorchRL's version reshapes the reward and fills in missing done entries, looking up
        # specs at every step; :meth:`_step` already writes the reward and all three done
        # entries in their specs' shapes, so only the optional type checks are left.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out


#: MuJoCo's warnings that mean the simulation blew up (it then resets the state to qpos0
#: silently, so the robot and objects would teleport mid-episode)
_INSTABILITY_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")


@functools.cache
def _instability_indices() -> tuple[int, ...]:
    import mujoco

    return tuple(int(getattr(mujoco.mjtWarning, name)) for name in _INSTABILITY_WARNINGS)


def physics_instability(
    before: tuple[int, ...], after: tuple[int, ...], obs: dict[str, Any]
) -> str | None:
    """Why a physics step is unstable, or None: a MuJoCo instability warning raised during the
    step (``before``/``after``: the counts of :data:`_INSTABILITY_WARNINGS`), or NaN/inf in one
    of the state observables the env reads (:data:`STATE_KEYS`).

    Examples:
        >>> import numpy as np
        >>> from ac2vla_rl.envs.robosuite_env import physics_instability
        >>> physics_instability((0, 0, 0), (0, 1, 0), {}) is not None
        True
        >>> physics_instability((0, 0, 0), (0, 0, 0), {"robot0_eef_pos": np.array([np.nan])})
        'NaN or inf in robot0_eef_pos'
        >>> physics_instability((0, 0, 0), (0, 0, 0), {"robot0_eef_pos": np.zeros(3)}) is None
        True
    """
    raised = [
        name.removeprefix("mjWARN_")
        for name, b, a in zip(_INSTABILITY_WARNINGS, before, after, strict=True)
        if a > b
    ]
    if raised:
        return (
            "MuJoCo warning " + ", ".join(raised) + " (MuJoCo reset the state to its initial pose)"
        )
    for key in STATE_KEYS:
        value = obs.get(key)
        if value is not None and not np.isfinite(value).all():
            return f"NaN or inf in {key}"
    return None


class _RobosuiteEnvMeta(_EnvPostInit):
    """Metaclass that returns a :class:`~torchrl.envs.ParallelEnv` for ``num_workers > 1``."""

    def __call__(
        cls,
        *args,
        num_workers: int = 1,
        mp_start_method: str = "spawn",
        use_buffers: bool = False,
        **kwargs,
    ):
        if isinstance(num_workers, bool) or not isinstance(num_workers, (int, np.integer)):
            raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        if num_workers == 1:
            return super().__call__(*args, **kwargs)
        if args:
            # validate eagerly, in this process, so bad input fails before workers start
            _validate_build_args(args[0], **kwargs)
        return ParallelEnv(
            int(num_workers),
            partial(cls, *args, **kwargs),
            mp_start_method=mp_start_method,
            use_buffers=use_buffers,
            metadata_from_workers=True,
        )


def _validate_build_args(
    task,
    robot: str = "Panda",
    image_size: int = 84,
    placement: str = "wide",
    perturb: Any = None,
    **_: Any,
) -> TaskSpec:
    spec = get_task(task)
    resolve_perturbation(spec, perturb)  # raises on a bad perturb, naming what is accepted
    import robosuite

    if robot not in robosuite.ALL_ROBOTS:
        raise ValueError(
            f"unknown robot {robot!r}; robosuite robots: {', '.join(robosuite.ALL_ROBOTS)}"
        )
    lo, hi = IMAGE_SIZE_RANGE
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)):
        raise ValueError(f"image_size must be an int in [{lo}, {hi}], got {image_size!r}")
    if not lo <= image_size <= hi:
        raise ValueError(f"image_size {image_size} is out of range; accepted: {lo} to {hi} pixels")
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r}; accepted: {', '.join(PLACEMENTS)}")
    return spec


class RobosuiteEnv(RobosuiteWrapper, metaclass=_RobosuiteEnvMeta):
    """A registered robosuite task (see :data:`ac2vla_rl.envs.TASKS`) as a TorchRL env.

    Builds the robosuite env with an OSC_POSE arm controller, ``hard_reset=False`` (resets take
    about 0.05 s instead of about 1 s) and fast software rendering, and exposes the keys
    documented on :class:`RobosuiteWrapper`.

    Args:
        task: a registered task name (``"Lift"``, ``"Stack"``, ``"PickPlaceCan"``, ``"Door"``)
            or ``task_id``.

    Keyword Args:
        robot: any robosuite robot name (``robosuite.ALL_ROBOTS``); ``"Panda"`` by default.
        image_size: height and width of the rendered images, 16 to 512 (default 84).
        pixels: render ``pixels``; ``False`` runs without rendering (experts, fast tests).
        wrist_camera: also render the wrist camera into ``pixels_wrist``.
        placement: ``"wide"`` (default: wider object placement ranges, so a policy has to look)
            or ``"default"`` (robosuite's own ranges).
        horizon: episode length in control steps; the task's default when ``None``.
        control_freq: control frequency in Hz (default 20).
        terminate_on_success: end the episode on the first success (default ``True``).
        reward_shaping: robosuite's dense shaped reward instead of the sparse one.
        fast_render: multisampling and reflections off (default ``True``).
        perturb: the perturbed suite's mid-episode object displacement (default ``None``, the
            standard suite; see :class:`RobosuiteWrapper` and
            :mod:`ac2vla_rl.envs.perturbation`). Passed on to ``ParallelEnv`` workers.
        num_workers: ``> 1`` returns a :class:`~torchrl.envs.ParallelEnv` of that many env
            processes (started with ``mp_start_method``, ``"spawn"`` by default: ``"fork"``
            hangs creating GL contexts unless ``LP_NUM_THREADS=0``).
        use_buffers: the ``ParallelEnv``'s shared buffers; ``False`` by default (the parent
            otherwise spin-waits and two workers are no faster than one).
        env_kwargs: extra keyword arguments for ``robosuite.make``.
        device: device of the output tensordicts.

    Raises:
        KeyError: unknown task.
        ValueError: unknown robot, image size out of range, unknown placement, a bad
            ``perturb``; at ``step``, an
            action of the wrong shape or dtype, or containing NaN/inf.
        RuntimeError: offscreen rendering is unavailable (the message says what to install).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from ac2vla_rl.envs import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", image_size=64)
        >>> check_env_specs(env)
        >>> td = env.rollout(5)
        >>> td["next", "pixels"].shape, td["task_id"][0].item()
        (torch.Size([5, 3, 64, 64]), 0)
        >>> RobosuiteEnv.instruction_of(td["task_id"][0])
        'lift the red cube'
    """

    def __init__(
        self,
        task: str | int | TaskSpec,
        *,
        robot: str = "Panda",
        image_size: int = 84,
        pixels: bool = True,
        wrist_camera: bool = False,
        placement: str = "wide",
        horizon: int | None = None,
        control_freq: float = 20,
        terminate_on_success: bool = True,
        reward_shaping: bool = False,
        fast_render: bool = True,
        perturb: Perturbation | dict[str, Any] | str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        **kwargs,
    ):
        spec = _validate_build_args(
            task, robot=robot, image_size=image_size, placement=placement, perturb=perturb
        )
        if horizon is not None and (isinstance(horizon, bool) or int(horizon) < 1):
            raise ValueError(f"horizon must be a positive number of steps, got {horizon!r}")
        if control_freq <= 0:
            raise ValueError(f"control_freq must be positive (Hz), got {control_freq!r}")
        self.robot = robot
        self.image_size = int(image_size)
        self.placement = placement
        self.control_freq = control_freq
        kwargs.update(
            task_spec=spec,
            robot=robot,
            image_size=int(image_size),
            placement=placement,
            control_freq=control_freq,
            reward_shaping=reward_shaping,
            pixels_flag=bool(pixels),
            wrist_flag=bool(wrist_camera),
            env_kwargs=dict(env_kwargs or {}),
        )
        super().__init__(
            task=spec,
            pixels=pixels,
            wrist_camera=wrist_camera,
            horizon=spec.horizon if horizon is None else int(horizon),
            terminate_on_success=terminate_on_success,
            fast_render=fast_render,
            perturb=perturb,
            **kwargs,
        )

    def _check_kwargs(self, kwargs: dict) -> None:
        if "task_spec" not in kwargs:
            raise TypeError("RobosuiteEnv needs a task")

    def _build_env(
        self,
        task_spec: TaskSpec,
        robot: str,
        image_size: int,
        placement: str,
        control_freq: float,
        reward_shaping: bool,
        pixels_flag: bool,
        wrist_flag: bool,
        env_kwargs: dict[str, Any],
    ):
        env = build_robosuite_env(
            task_spec,
            robot=robot,
            image_size=image_size,
            pixels=pixels_flag,
            wrist_camera=wrist_flag,
            placement=placement,
            horizon=self._horizon_arg,
            control_freq=control_freq,
            reward_shaping=reward_shaping,
            env_kwargs=env_kwargs,
        )
        return super()._build_env(env)

    @staticmethod
    def instruction_of(task_id: int | torch.Tensor) -> str:
        """The instruction of a ``task_id`` (an int or a one-element tensor)."""
        return get_task(int(task_id)).instruction


def build_robosuite_env(
    task: str | int | TaskSpec,
    *,
    robot: str = "Panda",
    image_size: int = 84,
    pixels: bool = True,
    wrist_camera: bool = False,
    placement: str = "wide",
    horizon: int | None = None,
    control_freq: float = 20,
    reward_shaping: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    model_seed: int = 0,
):
    """Build the raw robosuite env that :class:`RobosuiteEnv` wraps (same arguments).

    Renders the task's camera (``TaskSpec.camera``), plus the wrist camera when asked. OSC_POSE arm controller (robosuite's ``BASIC`` composite controller), ``hard_reset=False``,
    ``ignore_done=True``, the task's placement preset. robosuite draws some model properties when
    it builds the scene (Lift's cube size, for one) from numpy's global RNG: they are drawn under
    ``model_seed``, so every instance of a task is the same scene and ``set_seed`` alone fixes
    the episodes, in any process. Fast rendering is *not* applied here
    (see :func:`ac2vla_rl.envs.rendering.apply_fast_render`); the wrapper applies it.

    Examples:
        >>> from ac2vla_rl.envs.robosuite_env import build_robosuite_env
        >>> raw = build_robosuite_env("Lift", pixels=False)
        >>> raw.action_spec[0].shape
        (7,)
    """
    spec = _validate_build_args(task, robot=robot, image_size=image_size, placement=placement)
    _quiet_robosuite()
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    cameras = [spec.camera] + ([WRIST_CAMERA] if wrist_camera else [])
    make_kwargs: dict[str, Any] = dict(spec.env_kwargs)
    if placement == "wide" and spec.wide_placement is not None:
        make_kwargs["placement_initializer"] = spec.wide_placement(np.array(spec.table_offset))
    make_kwargs.update(
        robots=robot,
        controller_configs=load_composite_controller_config(controller="BASIC", robot=robot),
        has_renderer=False,
        has_offscreen_renderer=pixels,
        use_camera_obs=pixels,
        use_object_obs=True,
        camera_names=cameras,
        camera_heights=int(image_size),
        camera_widths=int(image_size),
        reward_shaping=reward_shaping,
        control_freq=control_freq,
        horizon=spec.horizon if horizon is None else int(horizon),
        ignore_done=True,
        hard_reset=False,
    )
    make_kwargs.update(env_kwargs or {})
    try:
        with _numpy_global_seed(model_seed):
            return robosuite.make(spec.env_name, **make_kwargs)
    except Exception as err:  # noqa: BLE001 - re-raised with what to install
        if pixels and _looks_like_gl_error(err):
            raise RuntimeError(f"{EGL_HELP} (robosuite said: {err!r})") from err
        raise


def _looks_like_gl_error(err: BaseException) -> bool:
    text = f"{type(err).__name__} {err}".lower()
    return any(word in text for word in ("egl", "opengl", "gl context", "osmesa", "glfw", "libgl"))


def make_env(task: str | int, num_workers: int = 1, **kwargs) -> RobosuiteWrapper | ParallelEnv:
    """Build a registered task's env: ``RobosuiteEnv(task, num_workers=..., **kwargs)``.

    Examples:
        >>> from ac2vla_rl.envs import make_env
        >>> env = make_env("Door", pixels=False)
        >>> env.rollout(2)["next", "object_state"].shape[0]
        2
    """
    return RobosuiteEnv(task, num_workers=num_workers, **kwargs)
