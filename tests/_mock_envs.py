"""Small deterministic TorchRL envs used by the transform tests (not project envs)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class VectorActionEnv(EnvBase):
    """A batched env whose envs have their own fixed episode length.

    Observations (all ``[*batch, 1]``): ``"observation"`` (float32, the number of
    steps taken in the current episode) and ``"episode_id"`` (int64, how many
    times this env has been reset). An env is done (terminated) once it has taken
    ``episode_lengths[i]`` steps, so envs of a batch reset at different times.
    The action is ignored by the dynamics, which makes the env deterministic
    whatever the policy.

    Args:
        episode_lengths: an int (same for every env) or a sequence/tensor of the
            env's batch shape.
        action_shape: per-env action shape, e.g. ``(3,)`` or ``(2, 3)`` or ``()``.
        action_dtype: float dtypes give ``Bounded(-1, 1)``, ``torch.bool`` gives
            ``Binary``, integer dtypes give ``Bounded(-3, 3)`` (discrete).
        batch_size: the env batch size.
    """

    def __init__(
        self,
        episode_lengths: int | Sequence[int] | torch.Tensor = 4,
        action_shape: Sequence[int] = (3,),
        action_dtype: torch.dtype = torch.float32,
        batch_size: Sequence[int] = (),
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        lengths = torch.as_tensor(episode_lengths, dtype=torch.int64)
        lengths = lengths.expand(self.batch_size).clone() if lengths.ndim == 0 else lengths
        if lengths.shape != self.batch_size:
            raise ValueError(
                f"episode_lengths shape {lengths.shape} != batch_size {self.batch_size}"
            )
        if (lengths < 1).any():
            raise ValueError("episode lengths must be >= 1")
        self.episode_lengths = lengths.unsqueeze(-1)
        shape = (*self.batch_size, *action_shape)
        if action_dtype.is_floating_point:
            action_spec = Bounded(-1.0, 1.0, shape=shape, dtype=action_dtype)
        elif action_dtype == torch.bool:
            n = shape[-1] if len(action_shape) else 1
            if not len(action_shape):
                action_spec = Categorical(2, shape=shape, dtype=torch.bool)
            else:
                action_spec = Binary(n=n, shape=shape, dtype=torch.bool)
        else:
            action_spec = Bounded(-3, 3, shape=shape, dtype=action_dtype)
        self.action_spec = action_spec
        self.observation_spec = Composite(
            observation=Unbounded((*self.batch_size, 1), dtype=torch.float32),
            episode_id=Unbounded((*self.batch_size, 1), dtype=torch.int64),
            shape=self.batch_size,
        )
        self.reward_spec = Unbounded((*self.batch_size, 1))
        self.done_spec = Categorical(2, dtype=torch.bool, shape=(*self.batch_size, 1))
        self.t = torch.zeros((*self.batch_size, 1), dtype=torch.int64)
        self.episode_id = torch.full((*self.batch_size, 1), -1, dtype=torch.int64)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            torch.manual_seed(seed)

    def _obs(self) -> TensorDict:
        done = self.t >= self.episode_lengths
        return TensorDict(
            {
                "observation": self.t.to(torch.float32),
                "episode_id": self.episode_id.clone(),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            reset = torch.ones_like(self.t, dtype=torch.bool)
        reset = reset.reshape(self.t.shape)
        self.t = torch.where(reset, 0, self.t)
        self.episode_id = torch.where(reset, self.episode_id + 1, self.episode_id)
        return self._obs()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.get(self.action_key)  # the action must be there
        self.t = self.t + 1
        out = self._obs()
        out.set("reward", torch.zeros((*self.batch_size, 1)))
        return out


def make_vector_env(
    episode_lengths: int | Sequence[int] = 4,
    action_shape: Sequence[int] = (3,),
    batch_size: Sequence[int] = (),
    action_dtype: torch.dtype = torch.float32,
    context: bool = False,
    cache: tuple[int, int] | None = None,
) -> EnvBase:
    """Factory (picklable through ``functools.partial``) for batched-env workers.

    ``context=True`` appends ``StepCounter`` + ``ActionContextTransform``;
    ``cache=(K, d)`` appends a ``CognitionCacheTransform``.
    """
    from torchrl.envs import StepCounter, TransformedEnv

    from ac2vla_rl.transforms import ActionContextTransform, CognitionCacheTransform

    env = VectorActionEnv(
        episode_lengths, action_shape=action_shape, action_dtype=action_dtype, batch_size=batch_size
    )
    if not context and cache is None:
        return env
    env = TransformedEnv(env)
    if context:
        env.append_transform(StepCounter())
        env.append_transform(ActionContextTransform())
    if cache is not None:
        env.append_transform(CognitionCacheTransform(slots=cache[0], feature_dim=cache[1]))
    return env
