"""Per-env cognition-cache state carried through TorchRL pipelines.

:class:`CognitionCacheTransform` is a :class:`~torchrl.envs.transforms.TensorDictPrimer`
that declares a fixed-size cache per environment as carried state (observation
*and* state spec, like recurrent states), fills it with an empty cache on reset
(partial resets included) and keeps plain-Python running hit/request totals.
The cache content itself only ever lives in the tensordict.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl._utils import _replace_last
from torchrl.data.tensor_specs import Binary, Composite, Unbounded
from torchrl.envs.transforms import TensorDictPrimer

from ac2vla_rl.keys import CACHE, CACHE_FIELDS
from ac2vla_rl.models.cache import DEFAULT_CHUNK_SHAPE, cache_layout

__all__ = [
    "CACHE_KEY",
    "CACHE_FIELDS",
    "CognitionCacheTransform",
    "cache_hit_rate",
]

CACHE_KEY = CACHE


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


def cache_hit_rate(
    tensordict: TensorDictBase,
    *,
    cache_key: NestedKey = CACHE_KEY,
    reduce: bool = False,
) -> torch.Tensor:
    """Hit rate ``hits / requests`` read from the cache entries of a tensordict.

    Args:
        tensordict (TensorDictBase): any tensordict holding ``(cache_key, "hits")``
            and ``(cache_key, "requests")`` (e.g. ``rollout["next"][..., -1]``).

    Keyword Args:
        cache_key (NestedKey, optional): root of the cache entries. Defaults to ``"cache"``.
        reduce (bool, optional): if ``True``, returns the scalar
            ``sum(hits) / sum(requests)`` over all entries; otherwise a float tensor
            of shape ``[*batch, 1]``. ``0.0`` wherever there were no requests.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.transforms import cache_hit_rate
        >>> td = TensorDict({"cache": {"hits": torch.tensor([[1], [0]]),
        ...                            "requests": torch.tensor([[4], [0]])}}, [2])
        >>> cache_hit_rate(td).squeeze(-1)
        tensor([0.2500, 0.0000])
        >>> cache_hit_rate(td, reduce=True)
        tensor(0.2500)
    """
    root = _as_tuple(cache_key)
    hits = tensordict.get((*root, "hits"))
    requests = tensordict.get((*root, "requests"))
    if reduce:
        hits, requests = hits.sum(), requests.sum()
    hits = hits.to(torch.get_default_dtype())
    requests = requests.to(torch.get_default_dtype())
    return torch.where(requests > 0, hits / requests.clamp_min(1), torch.zeros_like(hits))


class CognitionCacheTransform(TensorDictPrimer):
    """Declares and resets a per-env cognition cache carried from step to step.

    A subclass of :class:`~torchrl.envs.transforms.TensorDictPrimer`, the TorchRL
    mechanism for recurrent states: the cache entries are added to both the
    observation spec and the state spec, so

    * on reset they are set to an empty cache (zeros / ``False``) for the envs
      that reset, and left untouched for the others (partial resets);
    * on step, a value the policy wrote into ``("next", "cache", ...)`` is kept;
      otherwise the step's input value is copied into ``"next"``. Either way
      :func:`~torchrl.envs.utils.step_mdp` carries it to ``t+1`` in
      ``env.rollout``, collectors and batched envs (state entries are what
      ``SerialEnv``/``ParallelEnv`` forward to their workers).

    As with recurrent states, the policy must write the updated cache into
    ``("next", "cache", ...)`` and must not modify the input entries in place:
    when nothing is written, the carried ``"next"`` value shares storage with
    the input, so in-place edits would rewrite already recorded steps.

    Keys (per env, ``K = slots``, ``d = feature_dim``), all under ``cache_key``:

    * ``("cache", "z")``: ``float32 [K, d]``, cached features;
    * ``("cache", "key")``: ``int64 [K, 2]``, cache keys;
    * ``("cache", "valid")``: ``bool [K]``, slot occupied;
    * ``("cache", "age")``: ``int64 [K]``, slot age (maintained by the policy);
    * ``("cache", "hits")``: ``int64 [1]``, hits in the current episode;
    * ``("cache", "requests")``: ``int64 [1]``, lookups in the current episode;
    * ``("cache", "chunk")``: ``float32 [K, *chunk_shape]``, the action chunk decoded with
      each cached feature (read on a hit by ``RoutingConfig(hit_chunk="stored")``).

    The transform never modifies the content during a step: the policy does.
    Running statistics are plain Python integers (:attr:`total_hits`,
    :attr:`total_requests`, :attr:`episodes`, :attr:`running_hit_rate`,
    :meth:`reset_stats`): when a step's output has ``done`` set for an env, the
    final ``hits`` / ``requests`` of that episode are added. Only the ``done``
    flags present when this transform runs are seen, so put a
    ``StepCounter(max_steps=...)`` *before* it if truncations must be counted;
    episodes still running are not included. The totals live in the process
    that runs the transform (inside ``ParallelEnv`` workers they are not visible
    to the main process); :func:`cache_hit_rate` computes rates from collected
    data instead.

    Args:
        slots (int): number of cache slots ``K``.
        feature_dim (int): feature size ``d``.
        chunk_shape (tuple[int, int], optional): an action chunk's shape ``(H + 1, A)``.
            Defaults to the shipped teacher's ``(16, 7)``.

    Keyword Args:
        cache_key (NestedKey, optional): root of the cache entries. Defaults to ``"cache"``.
        reset_key (NestedKey, optional): partial-reset entry, inferred from the parent
            env when it has a single one.
        device (torch.device, optional): device of the specs (defaults to the parent's).

    Without an environment (:meth:`forward`, e.g. in a replay buffer) missing cache
    entries are added as an empty cache; present ones are left untouched.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from ac2vla_rl.transforms import CognitionCacheTransform
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), CognitionCacheTransform(slots=4, feature_dim=8))
        >>> td = env.reset()
        >>> td["cache", "z"].shape, td["cache", "valid"].any()
        (torch.Size([4, 8]), tensor(False))
        >>> def policy(td):  # a policy writes the next cache state, like an RNN
        ...     td = env.rand_action(td)
        ...     td["next", "cache", "hits"] = td["cache", "hits"] + 1
        ...     td["next", "cache", "requests"] = td["cache", "requests"] + 2
        ...     return td
        >>> r = env.rollout(3, policy)
        >>> r["next", "cache", "hits"].squeeze(-1)
        tensor([1, 2, 3])
        >>> r["cache", "hits"].squeeze(-1)
        tensor([0, 1, 2])
    """

    def __init__(
        self,
        slots: int,
        feature_dim: int,
        chunk_shape: tuple[int, int] = DEFAULT_CHUNK_SHAPE,
        *,
        cache_key: NestedKey = CACHE_KEY,
        reset_key: NestedKey | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if slots < 1 or feature_dim < 1:
            raise ValueError(f"slots and feature_dim must be >= 1, got {slots=}, {feature_dim=}.")
        self.slots = int(slots)
        self.feature_dim = int(feature_dim)
        chunk_shape = tuple(int(n) for n in chunk_shape)
        if len(chunk_shape) != 2 or min(chunk_shape) < 1:
            raise ValueError(
                f"chunk_shape must be (H + 1, A) with both >= 1, got {tuple(chunk_shape)}"
            )
        self.chunk_shape: tuple[int, int] = chunk_shape
        self.cache_key = unravel_key(cache_key)
        cache_spec = self.make_cache_spec(
            self.slots, self.feature_dim, device=device, chunk_shape=self.chunk_shape
        )
        primers = Composite(device=device)
        primers[self.cache_key] = cache_spec
        super().__init__(
            primers=primers,
            default_value=0.0,
            expand_specs=True,
            reset_key=reset_key,
            device=device,
        )
        # plain Python numbers only: never tensors of cache state
        self.total_hits: int = 0
        self.total_requests: int = 0
        self.episodes: int = 0

    @staticmethod
    def make_cache_spec(
        slots: int,
        feature_dim: int,
        device: torch.device | str | None = None,
        chunk_shape: tuple[int, int] = DEFAULT_CHUNK_SHAPE,
    ) -> Composite:
        """The unbatched spec of one env's cache (a ``Composite`` with the leaves of
        :func:`~ac2vla_rl.models.cache.cache_layout`)."""
        leaves = {
            name: (
                Binary(n=shape[-1], shape=shape, dtype=dtype, device=device)
                if dtype is torch.bool
                else Unbounded(shape, dtype=dtype, device=device)
            )
            for name, (shape, dtype) in cache_layout(slots, feature_dim, chunk_shape).items()
        }
        return Composite(leaves, device=device)

    @property
    def cache_keys(self) -> list[tuple[str, ...]]:
        """The nested cache keys, e.g. ``("cache", "z")``."""
        root = _as_tuple(self.cache_key)
        return [(*root, name) for name in CACHE_FIELDS]

    # ------------------------------------------------------------ stats
    @property
    def running_hit_rate(self) -> float:
        """``total_hits / total_requests`` over the episodes cleared so far (``0.0`` if none)."""
        return self.total_hits / self.total_requests if self.total_requests else 0.0

    def reset_stats(self) -> None:
        """Sets the running totals back to zero."""
        self.total_hits = 0
        self.total_requests = 0
        self.episodes = 0

    def hit_rate(self, tensordict: TensorDictBase, *, reduce: bool = False) -> torch.Tensor:
        """Hit rate read from ``tensordict``; see :func:`cache_hit_rate`."""
        return cache_hit_rate(tensordict, cache_key=self.cache_key, reduce=reduce)

    @property
    def done_key(self) -> NestedKey:
        """The done entry (sibling of ``reset_key``) that marks the end of an episode."""
        return _replace_last(self.reset_key, "done")

    def _accumulate(self, next_tensordict: TensorDictBase) -> None:
        root = _as_tuple(self.cache_key)
        hits = next_tensordict.get((*root, "hits"), default=None)
        requests = next_tensordict.get((*root, "requests"), default=None)
        done = next_tensordict.get(self.done_key, default=None)
        if hits is None or requests is None or done is None:
            return
        n = hits.shape[: hits.ndim - 1].numel()
        done = done.reshape(n, -1).any(-1)
        if not done.any():
            return
        self.total_hits += int(hits.reshape(n, -1)[done].sum())
        self.total_requests += int(requests.reshape(n, -1)[done].sum())
        self.episodes += int(done.sum())

    # ------------------------------------------------------------ hooks
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # TensorDictPrimer: keep what the policy wrote into "next", else carry the input value
        next_tensordict = super()._step(tensordict, next_tensordict)
        self._accumulate(next_tensordict)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        present = set(tensordict.keys(True, True))
        spec = self.make_cache_spec(
            self.slots, self.feature_dim, device=tensordict.device, chunk_shape=self.chunk_shape
        )
        root = _as_tuple(self.cache_key)
        for name in CACHE_FIELDS:
            key = (*root, name)
            if key not in present:
                tensordict.set(key, spec[name].zero(tensordict.batch_size))
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(slots={self.slots}, feature_dim={self.feature_dim}, "
            f"chunk_shape={self.chunk_shape}, "
            f"cache_key={self.cache_key!r})"
        )
