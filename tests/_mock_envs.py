"""Small deterministic TorchRL envs used by the transform tests (not project envs)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["SceneEnv", "VectorActionEnv", "make_scene_env", "make_vector_env"]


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


class SceneEnv(EnvBase):
    """Batched env of VLA observations whose image is fixed within an episode and changes at
    each reset.

    ``scene`` ``[B, 1]`` counts resets of each env. Env ``i``'s episodes last ``lengths[i]``
    steps, or, with ``max_length``, a length drawn from 1..``max_length`` at each reset (random
    partial resets). The image is seeded by the scene number (modulo ``images`` when given), so
    two envs, or two episodes of one env, can show the same image: a cache that leaked across
    a reset or between envs would hit there.
    """

    def __init__(
        self,
        lengths: Sequence[int] = (3, 5),
        *,
        max_length: int | None = None,
        images: int | None = None,
        image_size: int = 84,
        seed: int = 0,
    ):
        super().__init__(batch_size=torch.Size([len(lengths)]))
        b = len(lengths)
        self.lengths = torch.tensor(lengths)
        self.max_length, self.images, self.image_size = max_length, images, image_size
        self._gen = torch.Generator().manual_seed(seed)
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, (b, 3, image_size, image_size), dtype=torch.uint8),
            proprio=Unbounded((b, 9)),
            task_id=Categorical(4, (b, 1), dtype=torch.long),
            scene=Unbounded((b, 1), dtype=torch.long),
            shape=(b,),
        )
        self.action_spec = Bounded(-1, 1, (b, 7))
        self.reward_spec = Unbounded((b, 1))
        self._t = torch.zeros(b, dtype=torch.long)
        self._scene = torch.zeros(b, dtype=torch.long)

    def _image(self, scene: torch.Tensor) -> torch.Tensor:
        seeds = scene % self.images if self.images else scene
        gens = [torch.Generator().manual_seed(int(s)) for s in seeds]
        size = (3, self.image_size, self.image_size)
        return torch.stack(
            [torch.randint(0, 256, size, generator=g, dtype=torch.uint8) for g in gens]
        )

    def _obs(self):
        b = self.batch_size[0]
        return {
            "pixels": self._image(self._scene),
            "proprio": torch.zeros(b, 9),
            "task_id": torch.zeros(b, 1, dtype=torch.long),
            "scene": self._scene[:, None].clone(),
        }

    def _reset(self, td):
        b = self.batch_size[0]
        reset = (
            torch.ones(b, dtype=torch.bool)
            if td is None or "_reset" not in td.keys()
            else td["_reset"].reshape(b)
        )
        if self.max_length is not None:
            drawn = torch.randint(1, self.max_length + 1, (b,), generator=self._gen)
            self.lengths = torch.where(reset, drawn, self.lengths)
        self._scene = torch.where(reset, self._scene + 1, self._scene)
        self._t = torch.where(reset, torch.zeros_like(self._t), self._t)
        out = self._obs()
        out["done"] = torch.zeros(b, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(b, 1, dtype=torch.bool)
        return TensorDict(out, self.batch_size)

    def _step(self, td):
        b = self.batch_size[0]
        self._t += 1
        done = (self._t >= self.lengths)[:, None]
        out = self._obs()
        out.update(reward=torch.zeros(b, 1), done=done, terminated=done.clone())
        return TensorDict(out, self.batch_size)

    def _set_seed(self, seed):
        if seed is not None:
            self._gen.manual_seed(seed)
        return seed


def make_scene_env(
    batch: int, *, max_length: int, images: int, image_size: int, seed: int, cache: tuple
) -> EnvBase:
    """A :class:`SceneEnv` of ``batch`` envs with random episode lengths, the action context
    (``StepCounter`` + ``ActionContextTransform``) and a cognition cache
    (``cache = (slots, feature_dim, chunk_shape)``): a worker of a ``ParallelEnv`` of routed
    policies (picklable through ``functools.partial``)."""
    from torchrl.envs import TransformedEnv

    from ac2vla_rl.transforms import ActionContextTransform, CognitionCacheTransform

    env = TransformedEnv(
        SceneEnv(
            [1] * batch, max_length=max_length, images=images, image_size=image_size, seed=seed
        )
    )
    env.append_transform(ActionContextTransform.with_step_counter(env))
    slots, dim, chunk_shape = cache
    env.append_transform(
        CognitionCacheTransform(slots=slots, feature_dim=dim, chunk_shape=tuple(chunk_shape))
    )
    return env
