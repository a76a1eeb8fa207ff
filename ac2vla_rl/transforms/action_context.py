"""Previous-action context carried through TorchRL pipelines.

:class:`ActionContextTransform` extends TorchRL's
:class:`~torchrl.envs.transforms.LastAction` so that every observation carries

* ``prev_action``       -- :math:`a_{t-1}` (zeros right after a reset),
* ``action_delta``      -- :math:`a_{t-1} - a_{t-2}` (zeros until two actions
  of the current episode exist),
* ``action_delta_norm`` -- :math:`\\lVert a_{t-1} - a_{t-2} \\rVert_2`, shape ``[1]``.

The step index used to decide whether :math:`a_{t-2}` exists is TorchRL's own
``step_count`` entry written by :class:`~torchrl.envs.transforms.StepCounter`.
:func:`quantize_delta_norm` maps ``action_delta_norm`` to integer bins
(the paper's :math:`\\mathrm{Quant}(\\lVert \\Delta a \\rVert)`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.common import EnvBase
from torchrl.envs.transforms import (
    Compose,
    LastAction,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.transforms.utils import _get_reset

from ac2vla_rl.models.cache import delta_proxy, quantize_delta_norm

__all__ = [
    "ACTION_DELTA_KEY",
    "ACTION_DELTA_NORM_KEY",
    "PREV_ACTION_KEY",
    "STEP_COUNT_KEY",
    "ActionContextTransform",
    "find_step_counter",
    "has_step_count",
    "quantize_delta_norm",
]

PREV_ACTION_KEY = "prev_action"
ACTION_DELTA_KEY = "action_delta"
ACTION_DELTA_NORM_KEY = "action_delta_norm"
STEP_COUNT_KEY = "step_count"
_TRAJ_IDS_KEY = ("collector", "traj_ids")

_NO_STEP_COUNT = (
    "{cls} needs the step index {key!r} written by torchrl's StepCounter, but it is "
    "missing from the input tensordict. Append a StepCounter to the environment "
    "(before or after this transform), e.g. "
    "`env.append_transform(ActionContextTransform.with_step_counter(env))`."
)


def _delta_dtype(dtype: torch.dtype) -> torch.dtype:
    """``action_delta`` keeps floating action dtypes; other dtypes give the default float."""
    return dtype if dtype.is_floating_point else torch.get_default_dtype()


def _iter_transforms(transform: Transform):
    if isinstance(transform, Compose):
        for t in transform.transforms:
            yield from _iter_transforms(t)
    else:
        yield transform


def find_step_counter(
    env: EnvBase | None, step_count_key: NestedKey | None = None
) -> StepCounter | None:
    """Returns the first :class:`~torchrl.envs.transforms.StepCounter` found in ``env``'s chain.

    The search walks nested :class:`~torchrl.envs.TransformedEnv` instances
    (including transforms inside :class:`~torchrl.envs.transforms.Compose`) down
    to the base environment. Sub-environments of batched environments
    (``SerialEnv`` / ``ParallelEnv``) cannot be inspected this way; use
    :func:`has_step_count` for a spec-based check that also covers them.

    Args:
        env (EnvBase or None): the environment to inspect.
        step_count_key (NestedKey, optional): if given, only a counter writing
            this key is returned.

    Returns:
        the :class:`~torchrl.envs.transforms.StepCounter` instance, or ``None``.
    """
    while isinstance(env, TransformedEnv):
        for t in _iter_transforms(env.transform):
            if isinstance(t, StepCounter) and (
                step_count_key is None or unravel_key(step_count_key) in t.step_count_keys
            ):
                return t
        env = env.base_env
    return None


def has_step_count(env: EnvBase | None, step_count_key: NestedKey = STEP_COUNT_KEY) -> bool:
    """Tells whether ``env`` already provides a step index under ``step_count_key``.

    ``True`` when a :class:`~torchrl.envs.transforms.StepCounter` is found in the
    transform chain (:func:`find_step_counter`) or when ``step_count_key`` is
    both an observation and a state entry of ``env`` (which is what a
    ``StepCounter`` inside the sub-environments of a batched env produces).

    Args:
        env (EnvBase or None): the environment to inspect (``None`` gives ``False``).
        step_count_key (NestedKey, optional): the step-count entry. Defaults to ``"step_count"``.
    """
    if env is None:
        return False
    if find_step_counter(env, step_count_key) is not None:
        return True
    key = unravel_key(step_count_key)
    obs_keys = env.full_observation_spec.keys(True, True)
    state_spec = env.full_state_spec
    state_keys = state_spec.keys(True, True) if state_spec is not None else ()
    return key in obs_keys and key in state_keys


class ActionContextTransform(LastAction):
    """Writes the previous action, the last action change and its norm into the observation.

    A subclass of :class:`~torchrl.envs.transforms.LastAction`: ``LastAction``
    provides ``prev_action`` (the action at ``t-1``, written into ``"next"`` on
    every step and zeroed on reset, partial resets included). This subclass adds

    * ``action_delta`` = ``a(t-1) - a(t-2)``, zero until two actions of the
      current episode exist (i.e. while ``step_count < 2``);
    * ``action_delta_norm`` = ``||action_delta||_2`` over all action feature dims,
      shape ``[*batch, 1]``;
    * ``prev_action`` is additionally registered in the *state* spec, so that
      batched envs (``SerialEnv``/``ParallelEnv``), which forward only action
      and state entries to their workers, hand ``a(t-1)`` back to the transform
      at the next step (the same mechanism TorchRL uses for recurrent states).
      No other hidden entry is needed: at step ``t`` the transform reads
      ``a(t)`` (``"action"``) and ``a(t-1)`` (``"prev_action"``) and writes
      ``a(t)`` and ``a(t) - a(t-1)`` into ``"next"``.

    Whether ``a(t-1)`` exists is decided by TorchRL's
    :class:`~torchrl.envs.transforms.StepCounter` entry ``step_count`` (read from
    the step's input tensordict, so the ``StepCounter`` may sit before or after
    this transform). This transform never counts steps itself; use
    :meth:`with_step_counter` to add a ``StepCounter`` only when the env has none.

    Keys in: ``action`` (any shape ``[*batch, *A]`` and dtype), ``step_count``
    (``[*batch, 1]``, int64), ``prev_action`` (carried state).

    Keys out (observation, also in ``"next"``):

    * ``prev_action``: ``[*batch, *A]``, the action's dtype (Unbounded spec);
    * ``action_delta``: ``[*batch, *A]``, the action's dtype if it is floating
      point, the default float dtype otherwise;
    * ``action_delta_norm``: ``[*batch, 1]``, same dtype as ``action_delta``.

    Args:
        action_key (NestedKey, optional): the action entry. Defaults to ``"action"``.

    Keyword Args:
        prev_action_key (NestedKey, optional): defaults to ``"prev_action"``.
        action_delta_key (NestedKey, optional): defaults to ``"action_delta"``.
        action_delta_norm_key (NestedKey, optional): defaults to ``"action_delta_norm"``.
        step_count_key (NestedKey, optional): the ``StepCounter`` entry.
            Defaults to ``"step_count"``.
        reset_key (NestedKey, optional): the partial-reset entry, inferred from
            the parent env when it has a single one (see ``LastAction``).
        time_dim (int, optional): only used without an environment
            (:meth:`forward`, e.g. as a replay-buffer transform): the batch dim
            holding time in the data, or ``None`` (default) for independent
            transitions. See :meth:`forward`.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from ac2vla_rl.transforms import ActionContextTransform
        >>> base_env = ContinuousActionVecMockEnv()
        >>> env = TransformedEnv(base_env, ActionContextTransform.with_step_counter(base_env))
        >>> r = env.rollout(4)
        >>> bool((r["prev_action"][1:] == r["action"][:-1]).all())
        True
        >>> bool((r["prev_action"][0] == 0).all())
        True
        >>> bool(torch.allclose(r["action_delta"][2:], r["action"][1:-1] - r["action"][:-2]))
        True
        >>> r["action_delta_norm"].shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        action_key: NestedKey = "action",
        *,
        prev_action_key: NestedKey = PREV_ACTION_KEY,
        action_delta_key: NestedKey = ACTION_DELTA_KEY,
        action_delta_norm_key: NestedKey = ACTION_DELTA_NORM_KEY,
        step_count_key: NestedKey = STEP_COUNT_KEY,
        reset_key: NestedKey | None = None,
        time_dim: int | None = None,
    ) -> None:
        super().__init__(
            in_keys=[action_key], out_keys=[prev_action_key], default="zeros", reset_key=reset_key
        )
        self.action_delta_key = unravel_key(action_delta_key)
        self.action_delta_norm_key = unravel_key(action_delta_norm_key)
        self.step_count_key = unravel_key(step_count_key)
        self.time_dim = time_dim

    # ------------------------------------------------------------------ keys
    @property
    def action_key(self) -> NestedKey:
        return self.in_keys[0]

    @property
    def prev_action_key(self) -> NestedKey:
        return self.out_keys[0]

    @property
    def context_keys(self) -> list[NestedKey]:
        """The three observation entries written by this transform."""
        return [self.prev_action_key, self.action_delta_key, self.action_delta_norm_key]

    @classmethod
    def with_step_counter(
        cls,
        env: EnvBase | None = None,
        *,
        max_steps: int | None = None,
        **kwargs,
    ) -> Transform:
        """Builds the transform, preceded by a ``StepCounter`` only if ``env`` has none.

        Args:
            env (EnvBase, optional): the env the result will be appended to. If it
                already provides ``step_count`` (see :func:`has_step_count`), no
                second counter is created. ``None`` means "no counter yet".
            max_steps (int, optional): forwarded to the new ``StepCounter``. Passing
                it while ``env`` already counts steps raises a ``ValueError``
                (configure the existing counter instead).
            **kwargs: forwarded to :class:`ActionContextTransform`.

        Returns:
            ``ActionContextTransform(**kwargs)`` or
            ``Compose(StepCounter(max_steps), ActionContextTransform(**kwargs))``.

        Examples:
            >>> from torchrl.envs import TransformedEnv
            >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
            >>> from ac2vla_rl.transforms import ActionContextTransform
            >>> env = TransformedEnv(ContinuousActionVecMockEnv())
            >>> env.append_transform(ActionContextTransform.with_step_counter(env))  # doctest: +ELLIPSIS
            TransformedEnv(...)
            >>> t = ActionContextTransform.with_step_counter(env)  # env counts steps now
            >>> type(t).__name__
            'ActionContextTransform'
        """
        step_count_key = kwargs.get("step_count_key", STEP_COUNT_KEY)
        transform = cls(**kwargs)
        if has_step_count(env, step_count_key):
            if max_steps is not None:
                raise ValueError(
                    f"{env} already provides {step_count_key!r}; set max_steps on its "
                    "existing StepCounter instead of creating a second counter."
                )
            return transform
        if not isinstance(step_count_key, str):
            raise ValueError(
                "StepCounter only supports string step_count_key; add a StepCounter yourself."
            )
        return Compose(StepCounter(max_steps=max_steps, step_count_key=step_count_key), transform)

    # ----------------------------------------------------------------- specs
    def _action_spec(self, action_spec: Composite) -> TensorSpec:
        try:
            return action_spec[self.action_key]
        except KeyError:
            raise KeyError(
                f"{type(self).__name__} action key {self.action_key!r} is not in the "
                f"action spec {action_spec}."
            ) from None

    def _feature_ndim(self) -> int:
        parent = self.parent
        spec = self._action_spec(parent.full_action_spec)
        return spec.ndim - len(parent.batch_size)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        observation_spec = super().transform_observation_spec(observation_spec)
        parent = self.parent
        spec = self._action_spec(parent.full_action_spec)
        dtype = _delta_dtype(spec.dtype)
        observation_spec[self.action_delta_key] = Unbounded(
            shape=spec.shape, dtype=dtype, device=spec.device
        )
        observation_spec[self.action_delta_norm_key] = Unbounded(
            shape=(*parent.batch_size, 1), dtype=dtype, device=spec.device
        )
        return observation_spec

    def transform_input_spec(self, input_spec: TensorSpec) -> TensorSpec:
        input_spec = super().transform_input_spec(input_spec)
        spec = self._action_spec(input_spec["full_action_spec"])
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(
                shape=input_spec.shape, device=input_spec.device
            )
        input_spec["full_state_spec"][self.prev_action_key] = Unbounded(
            shape=spec.shape, dtype=spec.dtype, device=spec.device
        )
        return input_spec

    # ------------------------------------------------------------ env hooks
    @staticmethod
    def _delta_and_norm(
        action: torch.Tensor,
        prev_action: torch.Tensor | None,
        has_prev: torch.Tensor,
        feature_ndim: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``where(has_prev, action - prev_action, 0)`` and its L2 norm, ``[*batch, 1]``."""
        dtype = _delta_dtype(action.dtype)
        batch_shape = action.shape[: action.ndim - feature_ndim]
        if prev_action is None:
            delta = torch.zeros(action.shape, dtype=dtype, device=action.device)
        else:
            delta = action.to(dtype) - prev_action.to(dtype)
            mask = expand_as_right(has_prev.reshape(batch_shape), delta)
            delta = torch.where(mask, delta, torch.zeros((), dtype=dtype, device=delta.device))
        norm = delta_proxy(delta.reshape(*batch_shape, -1))
        return delta, norm

    def _has_history(
        self, step_count: torch.Tensor, batch_shape: torch.Size, k: int
    ) -> torch.Tensor:
        return (step_count >= k).reshape(*batch_shape, -1).all(-1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, default=None)
        if action is None:
            if self.missing_tolerance:
                return next_tensordict
            raise KeyError(f"{self}: {self.action_key!r} not found in tensordict {tensordict}")
        prev_action = tensordict.get(self.prev_action_key, default=None)
        step_count = tensordict.get(self.step_count_key, default=None)
        if step_count is None:
            raise KeyError(_NO_STEP_COUNT.format(cls=type(self).__name__, key=self.step_count_key))
        feature_ndim = self._feature_ndim()
        batch_shape = action.shape[: action.ndim - feature_ndim]
        has_prev = self._has_history(step_count, batch_shape, 1)
        if prev_action is None and has_prev.any():
            raise KeyError(
                f"{self}: {self.prev_action_key!r} is missing from the step input while "
                f"{self.step_count_key!r} says an earlier action exists."
            )
        # LastAction: next["prev_action"] = a(t)
        next_tensordict = super()._step(tensordict, next_tensordict)
        delta, norm = self._delta_and_norm(action, prev_action, has_prev, feature_ndim)
        next_tensordict.set(self.action_delta_key, delta)
        next_tensordict.set(self.action_delta_norm_key, norm)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        # LastAction zeroes "prev_action" where the env resets and keeps the carried
        # value elsewhere.
        tensordict_reset = super()._reset(tensordict, tensordict_reset)
        prev = tensordict_reset.get(self.prev_action_key)
        dtype = _delta_dtype(prev.dtype)
        batch_shape = prev.shape[: prev.ndim - self._feature_ndim()]
        zeros = {
            self.action_delta_key: torch.zeros(prev.shape, dtype=dtype, device=prev.device),
            self.action_delta_norm_key: torch.zeros(
                (*batch_shape, 1), dtype=dtype, device=prev.device
            ),
        }
        _reset = _get_reset(self.reset_key, tensordict)
        for key, fill in zeros.items():
            existing = tensordict.get(key, default=None)
            if existing is not None:
                fill = torch.where(expand_as_right(_reset, existing), fill, existing)
            tensordict_reset.set(key, fill)
        return tensordict_reset

    # ----------------------------------------------------------- no parent
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Fills the context entries of stored data (replay buffers, datasets).

        Uses ``action`` and ``step_count`` (required). Episode starts
        (``step_count == 0``) get zeros, as in the env.

        * ``time_dim=None`` (default): every element is an independent
          transition (e.g. randomly sampled from a replay buffer). Apart from
          episode starts, the stored ``prev_action`` / ``action_delta`` are kept;
          a ``KeyError`` is raised if they are needed but missing.
        * ``time_dim=d``: batch dim ``d`` is time (contiguous trajectory
          segments, e.g. rollouts or ``SliceSampler`` samples reshaped to
          ``[num_slices, slice_len]``). ``a(t-1)`` / ``a(t-2)`` are taken from the
          window where position ``t-1`` is the previous step of the same episode:
          ``step_count`` increases by one and, if present,
          ``("collector", "traj_ids")`` is unchanged. Where the needed history
          lies outside the window, stored values are kept as above.

        ``action_delta_norm`` is always recomputed from ``action_delta``. Only
        root entries are processed (``"next"`` is left untouched).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from ac2vla_rl.transforms import ActionContextTransform
            >>> td = TensorDict(
            ...     {"action": torch.tensor([[1.0], [3.0], [6.0], [2.0]]),
            ...      "step_count": torch.tensor([[0], [1], [2], [0]])},
            ...     batch_size=[4],
            ... )
            >>> td = ActionContextTransform(time_dim=-1)(td)
            >>> td["prev_action"].squeeze(-1)
            tensor([0., 1., 3., 0.])
            >>> td["action_delta"].squeeze(-1)
            tensor([0., 0., 2., 0.])
        """
        if tensordict.batch_dims == 0:
            return self.forward(tensordict.unsqueeze(0)).squeeze(0)
        action = tensordict.get(self.action_key)
        step_count = tensordict.get(self.step_count_key, default=None)
        if step_count is None:
            raise KeyError(_NO_STEP_COUNT.format(cls=type(self).__name__, key=self.step_count_key))
        batch_shape = tensordict.batch_size
        sc = step_count.reshape(*batch_shape, -1)[..., 0]
        # link[t]: position t-1 (along time) holds the previous step of the same episode
        link = torch.zeros(batch_shape, dtype=torch.bool, device=action.device)
        link2 = link.clone()  # ... and t-2 the one before
        a1 = a2 = torch.zeros_like(action)
        if self.time_dim is not None:
            if not -len(batch_shape) <= self.time_dim < len(batch_shape):
                raise ValueError(
                    f"time_dim={self.time_dim} is not a batch dim of a tensordict with "
                    f"batch_size={batch_shape}."
                )
            tdim = self.time_dim % len(batch_shape)
            length = batch_shape[tdim]

            def shift(x: torch.Tensor, fill: bool | int = 0) -> torch.Tensor:
                out = torch.full_like(x, fill)
                if length > 1:
                    out.narrow(tdim, 1, length - 1).copy_(x.narrow(tdim, 0, length - 1))
                return out

            link = (sc == shift(sc, -2) + 1) & (shift(torch.ones_like(link), False))
            traj = tensordict.get(_TRAJ_IDS_KEY, default=None)
            if traj is not None:
                traj = traj.reshape(*batch_shape, -1)[..., 0]
                link &= traj == shift(traj)
            link2 = link & shift(link, False)
            a1 = shift(action)
            a2 = shift(a1)
        zeros = torch.zeros_like(action)
        prev = torch.where(expand_as_right(link, action), a1, zeros)
        prev = self._fill_from_stored(tensordict, self.prev_action_key, prev, (sc > 0) & ~link)
        dtype = _delta_dtype(action.dtype)
        delta = a1.to(dtype) - a2.to(dtype)
        delta = torch.where(expand_as_right(link2, delta), delta, torch.zeros_like(delta))
        delta = self._fill_from_stored(tensordict, self.action_delta_key, delta, (sc >= 2) & ~link2)
        norm = delta_proxy(delta.reshape(*batch_shape, -1))
        tensordict.set(self.prev_action_key, prev)
        tensordict.set(self.action_delta_key, delta)
        tensordict.set(self.action_delta_norm_key, norm)
        return tensordict

    def _fill_from_stored(
        self,
        tensordict: TensorDictBase,
        key: NestedKey,
        value: torch.Tensor,
        need: torch.Tensor,
    ) -> torch.Tensor:
        if not need.any():
            return value
        stored = tensordict.get(key, default=None)
        if stored is None:
            raise KeyError(
                f"{type(self).__name__}.forward: {key!r} needs history outside the given "
                "window and no stored value is present."
            )
        return torch.where(expand_as_right(need, value), stored.to(value.dtype), value)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(action_key={self.action_key!r}, "
            f"keys_out={self.context_keys!r}, step_count_key={self.step_count_key!r})"
        )
