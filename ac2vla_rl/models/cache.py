"""The cognition cache's operators: action-delta proxy, robust vision hash, keys, LRU lookup and insert.

The paper's cache path (Sec. 3.3, eqs. vision_pool and cache_key, Algorithm 1 lines 7-11 and
17-18), one function per operator:

- :func:`delta_proxy`: ``||Delta a_t||``, the action-delta norm (``Delta a_t = a(t-1) - a(t-2)``,
  the ``action_delta`` that :class:`~ac2vla_rl.transforms.ActionContextTransform` carries);
- :func:`vision_pool`: ``v_bar = MeanPool(V)`` (eq. vision_pool);
- :func:`vision_hash`: the robust hash: normalise ``v_bar`` (centre, unit norm), project with a
  fixed random matrix, quantise to sign bits, hash the bit code (SplitMix64 finaliser);
- :func:`cache_key`: ``k_t = (Quant(||Delta a_t||), Hash(v_bar))``, int64 ``[B, 2]``;
- :func:`cache_lookup`: ``(h_t, z_t) = C.Get(k_t)`` over one env's ``K`` slots;
- :func:`cache_update`: LRU ages, the hit slot refreshed, and ``C.Put(k_t, z_t)`` into a free or
  the oldest slot, only where written (the caller writes on *request and miss*).

All functions are batched over envs (``[B, K, ...]`` cache state, one row per env, as
:class:`~ac2vla_rl.transforms.CognitionCacheTransform` keeps it) and never modify their inputs.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models.cache import cache_lookup, cache_update
    >>> z = torch.zeros(1, 2, 3); key = torch.zeros(1, 2, 2, dtype=torch.long)
    >>> valid = torch.zeros(1, 2, dtype=torch.bool); age = torch.zeros(1, 2, dtype=torch.long)
    >>> k = torch.tensor([[1, 42]])
    >>> cache_lookup(z, key, valid, k)[0].tolist()  # empty cache: a miss
    [False]
    >>> z, key, valid, age = cache_update(z, key, valid, age, k, torch.ones(1, 3),
    ...                                   hit_slot=torch.tensor([-1]), write=torch.tensor([True]))
    >>> hit, z_hit, slot = cache_lookup(z, key, valid, k)
    >>> hit.tolist(), z_hit.tolist(), slot.tolist()
    ([True], [[1.0, 1.0, 1.0]], [0])
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

from ac2vla_rl.keys import CACHE_FIELDS
from ac2vla_rl.models.config import VLAConfig

__all__ = [
    "CacheLookup",
    "DEFAULT_CHUNK_SHAPE",
    "HASH_MASK",
    "CacheState",
    "cache_layout",
    "quantize_delta_norm",
    "cache_key",
    "cache_lookup",
    "cache_update",
    "delta_proxy",
    "entry_lag",
    "fresh_entries",
    "hash_projection",
    "latest_lookup",
    "scene_change",
    "splitmix64",
    "vision_code",
    "vision_hash",
    "vision_pool",
    "vision_pool_stats",
]

#: hashes are non-negative int64 (63 bits)
HASH_MASK = (1 << 63) - 1
_M1, _M2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB


#: the action chunk shape ``(H + 1, A)`` of the shipped teacher (``VLAConfig``'s defaults)
DEFAULT_CHUNK_SHAPE = (VLAConfig.chunk_len, VLAConfig.action_dim)


def cache_layout(
    slots: int, dim: int, chunk_shape: tuple[int, int] = DEFAULT_CHUNK_SHAPE
) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """The cache layout, defined once: each entry's per-env shape and dtype for ``slots`` slots
    of ``dim``-sized features and the action chunks ``chunk_shape`` decoded from them
    (:class:`CacheState`, the :class:`~ac2vla_rl.transforms.CognitionCacheTransform` spec and
    the policies read it).

    Examples:
        >>> from ac2vla_rl.models.cache import cache_layout
        >>> cache_layout(4, 8)["key"]
        ((4, 2), torch.int64)
    """
    return {
        "z": ((slots, dim), torch.float32),
        "key": ((slots, 2), torch.int64),
        "valid": ((slots,), torch.bool),
        "age": ((slots,), torch.int64),
        "hits": ((1,), torch.int64),
        "requests": ((1,), torch.int64),
        "chunk": ((slots, *chunk_shape), torch.float32),
    }


class CacheLookup(NamedTuple):
    """The cache key and lookup of a step (``B`` envs): ``key`` int64 ``[B, 2]``, ``hit`` bool
    ``[B]`` (the key is in the env's cache), ``z`` ``[B, d]`` (the stored feature where hit),
    ``slot`` ``[B]`` (its slot), ``chunk`` ``[B, H+1, A]`` (the chunk decoded with that feature)
    and ``lag`` int64 ``[B]`` (the steps since it was computed; 0 on a miss); with
    ``RoutingConfig.reuse="latest"``, ``hit`` means a plan is available and ``change`` says how
    far the scene moved since it was made."""

    key: torch.Tensor
    hit: torch.Tensor
    z: torch.Tensor
    slot: torch.Tensor
    chunk: torch.Tensor
    lag: torch.Tensor
    #: ``reuse="latest"``: the share of vision-code bits changed since the found plan's frame
    #: ``[B]`` (:func:`scene_change`); None with ``reuse="key"``
    change: torch.Tensor | None = None


class CacheState(NamedTuple):
    """One batch of per-env caches: ``z`` ``[B, K, d]``, ``key`` ``[B, K, 2]``, ``valid``
    ``[B, K]``, ``age`` ``[B, K]``, ``hits`` ``[B, 1]``, ``requests`` ``[B, 1]``, ``chunk``
    ``[B, K, H+1, A]`` (the action chunk decoded when each ``z`` was written)
    (:func:`cache_layout`; the :class:`~ac2vla_rl.transforms.CognitionCacheTransform` entries).

    Examples:
        >>> from ac2vla_rl.models.cache import CacheState
        >>> CacheState.empty(2, slots=4, dim=8).z.shape
        torch.Size([2, 4, 8])
    """

    z: torch.Tensor
    key: torch.Tensor
    valid: torch.Tensor
    age: torch.Tensor
    hits: torch.Tensor
    requests: torch.Tensor
    chunk: torch.Tensor

    @classmethod
    def empty(
        cls,
        batch: int,
        slots: int,
        dim: int,
        device: Any = None,
        chunk_shape: tuple[int, int] = DEFAULT_CHUNK_SHAPE,
    ) -> CacheState:
        """An empty cache for ``batch`` envs."""
        layout = cache_layout(slots, dim, chunk_shape)
        return cls(
            *(
                torch.zeros(batch, *shape, dtype=dtype, device=device)
                for shape, dtype in layout.values()
            )
        )


assert CacheState._fields == CACHE_FIELDS == tuple(cache_layout(1, 1))


def delta_proxy(action_delta: torch.Tensor) -> torch.Tensor:
    """``DeltaProxy``: ``||Delta a_t||`` ``[..., 1]`` from ``action_delta`` ``[..., A]`` (a(t-1) - a(t-2)).

    The one definition of the norm: :class:`~ac2vla_rl.transforms.ActionContextTransform` writes
    it as ``action_delta_norm`` and the routed policy reads that entry. Floating inputs keep
    their dtype; others are computed in float32.
    """
    if not action_delta.dtype.is_floating_point:
        action_delta = action_delta.float()
    return torch.linalg.vector_norm(action_delta, dim=-1, keepdim=True)


def quantize_delta_norm(
    norm: torch.Tensor,
    num_bins: int = 8,
    max_norm: float = 1.0,
) -> torch.Tensor:
    """Quantises ``action_delta_norm`` into ``num_bins`` uniform bins (the paper's Quant(||Δa||)).

    Bin ``i`` covers ``[i * max_norm / num_bins, (i + 1) * max_norm / num_bins)``;
    negative values fall in bin ``0``; values ``>= max_norm``, ``+inf`` and ``NaN``
    fall in the last bin ``num_bins - 1``. The output has the shape of ``norm``
    (``[..., 1]`` for an ``action_delta_norm`` entry), so it can be concatenated
    into an integer cache key.

    Args:
        norm (torch.Tensor): non-negative norms (any floating or integer dtype).
        num_bins (int, optional): number of bins, ``>= 1``. Defaults to ``8``.
        max_norm (float, optional): upper edge of the last regular bin, ``> 0``.
            For actions bounded in ``[-1, 1]^A`` the largest possible norm is
            ``2 * sqrt(A)``. Defaults to ``1.0``.

    Returns:
        an ``int64`` tensor with values in ``[0, num_bins - 1]``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import quantize_delta_norm
        >>> quantize_delta_norm(torch.tensor([0.0, 0.1, 0.5, 0.99, 1.0, 7.0]), num_bins=4, max_norm=1.0)
        tensor([0, 0, 2, 3, 3, 3])
    """
    if num_bins < 1:
        raise ValueError(f"num_bins must be >= 1, got {num_bins}.")
    if not max_norm > 0:
        raise ValueError(f"max_norm must be > 0, got {max_norm}.")
    norm = torch.as_tensor(norm)
    if not norm.dtype.is_floating_point:
        norm = norm.to(torch.get_default_dtype())
    norm = torch.nan_to_num(norm, nan=max_norm, posinf=max_norm, neginf=0.0)
    scaled = norm.clamp(0.0, max_norm) * (num_bins / max_norm)
    return scaled.floor().to(torch.int64).clamp_(0, num_bins - 1)


def vision_pool(tokens: torch.Tensor) -> torch.Tensor:
    """Eq. vision_pool: ``v_bar = MeanPool(V)``, ``[B, N, d] -> [B, d]``."""
    return tokens.mean(dim=-2)


@torch.no_grad()
def vision_pool_stats(
    encode_vision, pixels: torch.Tensor, batch_size: int = 256
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation ``[d]`` of ``v_bar`` over ``pixels`` ``[N, 3, H, W]``: the
    hash's calibration (``encode_vision``: e.g. ``DenseVLA.encode_vision``)."""
    v = torch.cat(
        [
            vision_pool(encode_vision(pixels[i : i + batch_size]))
            for i in range(0, pixels.shape[0], batch_size)
        ]
    )
    return v.mean(0), v.std(0)


def hash_projection(dim: int, bits: int, seed: int = 0) -> torch.Tensor:
    """The fixed random projection ``[dim, bits]`` of :func:`vision_hash` (Gaussian, seeded)."""
    if not 1 <= bits <= 62:
        raise ValueError(f"hash bits must be in [1, 62], got {bits}")
    gen = torch.Generator().manual_seed(int(seed))
    return torch.randn(dim, bits, generator=gen)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64's finaliser on int64 (wrapping arithmetic), masked to 63 bits."""
    x = x.to(torch.int64)
    x = x ^ (x >> 30) & ((1 << 34) - 1)
    x = x * _signed(_M1)
    x = x ^ (x >> 27) & ((1 << 37) - 1)
    x = x * _signed(_M2)
    x = x ^ (x >> 31) & ((1 << 33) - 1)
    return x & HASH_MASK


def _signed(c: int) -> int:
    return c - (1 << 64) if c >= 1 << 63 else c


def vision_hash(
    v_bar: torch.Tensor,
    projection: torch.Tensor,
    center: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Hash(v_bar)``: normalise, project, quantise to sign bits, hash; int64 ``[B]``
    (``splitmix64`` of :func:`vision_code`).

    Args:
        v_bar: pooled vision features ``[B, d]``.
        projection: ``[d, bits]`` from :func:`hash_projection`.
        center: subtracted before normalising: the features' mean over typical scenes, so
            the bits encode how a scene differs from the usual one (None: each vector's own
            feature mean, which leaves the static scene content in and hashes coarsely).
        scale: per-feature spread over typical scenes; features are divided by it (whitening,
            so every direction of variation counts alike). None: no scaling.

    Nearby features give the same bits unless a projection lands within the noise of zero, so
    tiny feature noise rarely changes the hash while different scenes do (rates measured in
    ``tests/test_router.py``).
    """
    return splitmix64(vision_code(v_bar, projection, center, scale))


def vision_code(
    v_bar: torch.Tensor,
    projection: torch.Tensor,
    center: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:
    """The sign bits of :func:`vision_hash` before hashing: bit ``j`` of the int64 ``[B]`` code
    is 1 where the normalised ``v_bar`` projects positively on column ``j`` of ``projection``
    (``center`` and ``scale`` as there). Codes of two frames differ in as many bits as their
    features fall on opposite sides of the projection planes (:func:`scene_change`).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import hash_projection, vision_code
        >>> proj = hash_projection(8, 4)
        >>> v = torch.randn(2, 8)
        >>> bool((vision_code(v, proj) == vision_code(v * 3.0, proj)).all())  # scale-free
        True
    """
    x = v_bar.float()
    x = x - (x.mean(-1, keepdim=True) if center is None else center.to(x))
    if scale is not None:
        x = x / scale.to(x)
    x = F.normalize(x, dim=-1)
    bits = (x @ projection.to(x)) > 0
    weights = 1 << torch.arange(bits.shape[-1], device=bits.device, dtype=torch.int64)
    return (bits.to(torch.int64) * weights).sum(-1)


def scene_change(code: torch.Tensor, other: torch.Tensor, bits: int) -> torch.Tensor:
    """The share of the ``bits`` sign bits in which two :func:`vision_code` codes differ, float
    ``[B]`` in [0, 1]: 0 for the same side of every projection plane, about 0.5 for unrelated
    scenes (the Hamming distance of the codes over ``bits``).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import scene_change
        >>> scene_change(torch.tensor([0b1011, 5]), torch.tensor([0b0011, 5]), bits=4).tolist()
        [0.25, 0.0]
    """
    x = torch.bitwise_xor(code, other)[..., None]
    shifts = torch.arange(int(bits), device=x.device, dtype=x.dtype)
    return torch.bitwise_and(torch.bitwise_right_shift(x, shifts), 1).sum(-1).float() / float(bits)


def cache_key(
    delta_norm: torch.Tensor,
    v_bar: torch.Tensor,
    projection: torch.Tensor,
    *,
    num_bins: int = 8,
    max_norm: float = 1.0,
    center: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. cache_key: ``k_t = (Quant(||Delta a_t||), Hash(v_bar))``, int64 ``[B, 2]``.

    ``delta_norm`` ``[B, 1]`` (:func:`delta_proxy`), quantised by
    :func:`~ac2vla_rl.transforms.quantize_delta_norm` into ``num_bins`` bins up to ``max_norm``.
    """
    q = quantize_delta_norm(delta_norm.reshape(-1), num_bins=num_bins, max_norm=max_norm)
    h = vision_hash(v_bar, projection, center, scale)
    return torch.stack((q.to(torch.int64), h), dim=-1)


def cache_lookup(
    z: torch.Tensor, key: torch.Tensor, valid: torch.Tensor, query: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``C.Get(k_t)`` per env: a valid slot whose key equals ``query``.

    Args:
        z: ``[B, K, d]`` cached features; key: ``[B, K, 2]``; valid: bool ``[B, K]``;
        query: ``[B, 2]``.

    Returns:
        ``(hit bool [B], z_hit [B, d] (zeros on a miss), slot int64 [B] (-1 on a miss))``; the
        first matching slot wins (keys are unique per env by construction).
    """
    match = valid & (key == query[:, None, :]).all(-1)  # [B, K]
    hit = match.any(-1)
    slot = torch.where(
        hit, match.to(torch.int8).argmax(-1), torch.full_like(hit, -1, dtype=torch.long)
    )
    return hit, _slot_feature(z, hit, slot), slot


def _slot_feature(z: torch.Tensor, hit: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
    """Each env's feature in ``slot`` ``[B]`` of ``z`` ``[B, K, d]``, zeros where not ``hit``."""
    z_hit = z.gather(1, slot.clamp_min(0)[:, None, None].expand(-1, 1, z.shape[-1]))[:, 0]
    return torch.where(hit[:, None], z_hit, torch.zeros_like(z_hit))


def latest_lookup(
    z: torch.Tensor, valid: torch.Tensor, age: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``C.Get`` of the last plan, whatever its key (``RoutingConfig.reuse="latest"``): the
    valid entry written most recently (the lowest age) in each env's cache.

    Args:
        z: ``[B, K, d]`` cached features; valid: bool ``[B, K]`` (the entries a lookup may
            return, e.g. :func:`fresh_entries`); age: int64 ``[B, K]``.

    Returns:
        ``(available bool [B], z [B, d] (zeros where none), slot int64 [B] (-1 where none))``,
        as :func:`cache_lookup` returns them.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import latest_lookup
        >>> z = torch.arange(4.0).reshape(1, 2, 2)
        >>> hit, z_hit, slot = latest_lookup(z, torch.tensor([[True, True]]), torch.tensor([[3, 1]]))
        >>> hit.tolist(), z_hit.tolist(), slot.tolist()
        ([True], [[2.0, 3.0]], [1])
    """
    hit = valid.any(-1)
    big = torch.iinfo(torch.int64).max
    newest = torch.where(valid, age, torch.full_like(age, big)).argmin(-1)
    slot = torch.where(hit, newest, torch.full_like(newest, -1))
    return hit, _slot_feature(z, hit, slot), slot


def entry_lag(age: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
    """Steps since the ``z`` of each env's ``slot`` was computed, ``[B]`` int64 (0 where
    ``slot`` is -1, a miss), read from the cache state *before* this step's update: an entry
    written at step ``s`` has age 0 at step ``s + 1``'s lookup, so its lag is ``age + 1``.

    Meaningful when hits do not refresh ages (a ``cache_max_age`` is set).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import entry_lag
        >>> entry_lag(torch.tensor([[0, 2], [1, 0]]), torch.tensor([1, -1])).tolist()
        [3, 0]
    """
    lag = age.gather(1, slot.clamp_min(0)[:, None])[:, 0] + 1
    return torch.where(slot >= 0, lag, torch.zeros_like(lag))


def fresh_entries(valid: torch.Tensor, age: torch.Tensor, max_age: int | None) -> torch.Tensor:
    """The entries a lookup may return: ``valid`` ``[B, K]`` whose ``z`` was computed fewer than
    ``max_age`` steps before this one (``age < max_age``, the age counting steps since the write;
    None: every valid entry). An expired entry is a miss, so a stale ``z`` is recomputed.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.cache import fresh_entries
        >>> fresh_entries(torch.tensor([[True, True, False]]), torch.tensor([[0, 2, 0]]), 2)
        tensor([[ True, False, False]])
    """
    if max_age is None:
        return valid
    return valid & (age < int(max_age))


def cache_update(
    z: torch.Tensor,
    key: torch.Tensor,
    valid: torch.Tensor,
    age: torch.Tensor,
    query: torch.Tensor,
    new_z: torch.Tensor,
    *,
    hit_slot: torch.Tensor,
    write: torch.Tensor,
    refresh_hits: bool = True,
    chunk: torch.Tensor | None = None,
    new_chunk: torch.Tensor | None = None,
) -> tuple[torch.Tensor, ...]:
    """One step of the LRU cache per env, out of place.

    Every valid slot ages by one; a hit slot (``hit_slot >= 0``) is refreshed to age 0 when
    ``refresh_hits`` (LRU; without it an entry's age counts the steps since its ``z`` was
    computed, see :func:`fresh_entries`); where ``write`` is True, ``(query, new_z)`` go into
    the slot that holds the same key (an expired entry), else the first free slot, else the
    oldest one, at age 0.

    Args:
        z, key, valid, age: the cache state ``[B, K, d]``, ``[B, K, 2]``, ``[B, K]``, ``[B, K]``.
        query: the step's keys ``[B, 2]``; new_z: ``[B, d]`` the features to write.
        hit_slot: int64 ``[B]`` from :func:`cache_lookup`.
        write: bool ``[B]`` (``request & ~hit`` in Algorithm 1).
        refresh_hits: reset a hit slot's age (LRU); False with a reuse age limit.
        chunk, new_chunk: the cached action chunks ``[B, K, H+1, A]`` and this step's
            ``[B, H+1, A]``, written into the same slots as ``new_z`` (both or neither).

    Returns:
        the new ``(z, key, valid, age)``, and the new ``chunk`` last when ``chunk`` is given.
    """
    if (chunk is None) != (new_chunk is None):
        raise ValueError("cache_update takes both chunk and new_chunk, or neither")
    # selections only (no boolean indexing, so it compiles to one graph with static shapes)
    slots = torch.arange(valid.shape[1], device=valid.device)
    age = torch.where(valid, age + 1, torch.zeros_like(age))
    if refresh_hits:  # hit_slot -1 (a miss) matches no slot
        age = torch.where(slots == hit_slot.reshape(-1, 1), torch.zeros_like(age), age)
    # the slot to write: the one holding the same (expired) key, else a free one, else the oldest
    free = ~valid
    oldest = torch.where(valid, age, torch.full_like(age, -1)).argmax(-1)
    target = torch.where(free.any(-1), free.to(torch.int8).argmax(-1), oldest)
    same = valid & (key == query[:, None, :]).all(-1)
    target = torch.where(same.any(-1), same.to(torch.int8).argmax(-1), target)
    put = (slots == target[:, None]) & write.reshape(-1, 1)  # [B, K]
    z = torch.where(put[..., None], new_z[:, None].to(z.dtype), z)
    key = torch.where(put[..., None], query[:, None], key)
    valid = valid | put
    age = torch.where(put, torch.zeros_like(age), age)
    if chunk is None:
        return z, key, valid, age
    chunk = torch.where(put[..., None, None], new_chunk[:, None].to(chunk.dtype), chunk)
    return z, key, valid, age, chunk
