"""On-policy data for distillation, DAgger style: TorchRL collectors, teacher labels, a replay
buffer of consecutive frames.

- :class:`DAggerPolicy`: at every step the routed student runs Algorithm 1 (keeping its cache
  state, so its cache cue is the closed-loop one) and the dense teacher runs on the same
  observation; the teacher's cognition feature ``z_tea`` is written as the label, with the cue
  the router read. The executed action is the teacher's in an episode with probability ``beta``
  (drawn at each episode start), else the student's (the DAgger mixing schedule);
- :func:`gather_round`: one round of ``frames`` steps with a TorchRL ``Collector`` (or a
  ``MultiSyncCollector`` over ``workers`` processes), returned as the frames to store
  (:data:`FRAME_KEYS`, plus an ``episode`` id unique over rounds);
- :func:`make_replay_buffer`: a ``ReplayBuffer`` over ``LazyMemmapStorage`` with a
  ``SliceSampler`` drawing pairs of consecutive frames of one episode (the temporal penalty and
  the previous step's ``z`` for the reuse labels);
- :func:`demo_frames`: scripted-expert demos (``train/collect.py``) as frames of the same form,
  labelled by the teacher (the cue of an empty cache: reuse was never possible there).

Examples:
    >>> import torch
    >>> from ac2vla_rl.distill.gather import make_replay_buffer
    >>> from tensordict import TensorDict
    >>> rb = make_replay_buffer(100, batch_pairs=2)
    >>> rb.extend(TensorDict({"episode": torch.tensor([0, 0, 0, 1, 1]),
    ...                       "x": torch.arange(5.0)}, [5]))  # doctest: +ELLIPSIS
    tensor(...)
    >>> pairs = rb.sample().reshape(2, 2)
    >>> bool((pairs["episode"][:, 0] == pairs["episode"][:, 1]).all())
    True
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

from ac2vla_rl.models.cache import quantize_delta_norm
from ac2vla_rl.models.router import cache_cue, no_plan_cue
from ac2vla_rl.policy.base import episode_starts, flatten_observation
from ac2vla_rl.policy.routed import RoutedVLAPolicy

__all__ = [
    "CACHE_AVAILABLE",
    "CHUNK_CACHED",
    "CUE",
    "DAggerPolicy",
    "FRAME_KEYS",
    "TEACHER_ACTS",
    "Z_CACHED",
    "Z_TEACHER",
    "demo_frames",
    "gather_round",
    "make_replay_buffer",
]

#: the teacher's cognition feature on the frame (the distillation label)
Z_TEACHER = ("distill", "z_teacher")
#: the cache cue the router read on the frame (its closed-loop input)
CUE = ("distill", "cue")
#: whether the teacher's action was executed on the frame
TEACHER_ACTS = ("distill", "teacher_acts")
#: whether the frame's cache key was in the student's cache (a reuse was possible)
CACHE_AVAILABLE = ("distill", "cache_available")
#: the student's cached feature for that key (zeros where none): what a reuse would give
Z_CACHED = ("distill", "z_cached")
#: with ``reuse="latest"``: the chunk a reuse would execute on the frame (the last plan's,
#: advanced by its age; zeros where none), against which the teacher's fresh chunk labels reuse
CHUNK_CACHED = ("distill", "chunk_cached")
#: what a stored frame holds (plus ``"episode"``)
FRAME_KEYS = (
    "pixels",
    "proprio",
    "task_id",
    "prev_action",
    "step_count",
    Z_TEACHER,
    CUE,
    TEACHER_ACTS,
    CACHE_AVAILABLE,
    Z_CACHED,
    CHUNK_CACHED,
)


class DAggerPolicy(TensorDictModuleBase):
    """The gathering policy: the routed student acts or shadows, the teacher labels (module
    docstring).

    Args:
        student: the :class:`~ac2vla_rl.policy.RoutedVLAPolicy` being distilled (its teacher
            labels).

    Keyword Args:
        beta: the probability that the teacher acts in an episode (1.0: the teacher always
            acts; 0.0: the student always acts).
        seed: seeds the per-episode draws and the teacher's DDIM noise.

    Keys: in as :class:`~ac2vla_rl.policy.RoutedVLAPolicy` plus ``is_init``; out its keys plus
    ``("distill", "z_teacher")`` ``[*B, d]``, ``("distill", "cue")`` ``[*B, C]``,
    ``("distill", "teacher_acts")`` bool ``[*B, 1]``, ``("distill", "cache_available")`` bool
    ``[*B, 1]`` and ``("distill", "z_cached")`` ``[*B, d]`` (the student's cache lookup: whether
    the key was there and its feature, what a reuse would have given).
    """

    def __init__(self, student: RoutedVLAPolicy, *, beta: float = 1.0, seed: int = 0):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        self.student = student
        self.beta = float(beta)
        self.in_keys = [*student.in_keys, "is_init"]
        self.out_keys = [
            *student.out_keys,
            Z_TEACHER,
            CUE,
            TEACHER_ACTS,
            CACHE_AVAILABLE,
            Z_CACHED,
            CHUNK_CACHED,
        ]
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Reseed the episode draws, the teacher's noise and the student's noise."""
        dev = self.student.device
        self.draws = torch.Generator(device="cpu").manual_seed(int(seed))
        self.teacher_noise = torch.Generator(device=dev).manual_seed(int(seed) + 1)
        self.student.reset_noise(int(seed) + 2)
        self._teacher_acts: torch.Tensor | None = None

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        student = self.student
        out, lead, out_device = student.routed_step(tensordict)
        student.write_step(tensordict, out, lead, out_device)
        teacher = student.vla
        px, proprio, task_id, _, _ = flatten_observation(tensordict, student.config, student.device)
        n = px.shape[0]
        z_tea = teacher.forward_z(px, proprio, task_id)
        starts = episode_starts(tensordict, n, torch.device("cpu"))
        if self._teacher_acts is None or self._teacher_acts.shape[0] != n:
            self._teacher_acts = torch.zeros(n, dtype=torch.bool)
            starts = torch.ones(n, dtype=torch.bool)
        draw = torch.rand(n, generator=self.draws) < self.beta
        self._teacher_acts = torch.where(starts, draw, self._teacher_acts)
        acts = self._teacher_acts.to(student.device)
        action = tensordict.get("action").reshape(n, -1).to(student.device)
        if bool(acts.any()):
            chunk = teacher.sample_actions(
                z_tea, generator=self.teacher_noise, steps=student.ddim_steps
            )
            action = torch.where(acts[:, None], chunk[:, 0].clamp(-1.0, 1.0), action)
        cue = out.cue if out.cue is not None else _empty_cue(tensordict, student)
        available = out.available
        if available is None:
            available = torch.zeros(n, 1, dtype=torch.bool, device=student.device)
        cached = out.cached_z if out.cached_z is not None else torch.zeros_like(z_tea)
        cached_chunk = out.cached_chunk
        if cached_chunk is None:
            cached_chunk = torch.zeros(n, *student.config.chunk_shape, device=student.device)
        for key, value in (
            ("action", action),
            (Z_TEACHER, z_tea),
            (CUE, cue),
            (TEACHER_ACTS, acts[:, None]),
            (CACHE_AVAILABLE, available),
            (Z_CACHED, cached.to(z_tea.dtype)),
            (CHUNK_CACHED, cached_chunk.float()),
        ):
            tensordict.set(key, value.reshape(*lead, *value.shape[1:]).to(out_device))
        return tensordict


def _empty_cue(tensordict: TensorDictBase, student: RoutedVLAPolicy) -> torch.Tensor:
    """The cue of an empty cache (the delta bin alone), when the student's router read none."""
    rc = student.model.router_config
    norm = tensordict.get("action_delta_norm").reshape(-1)
    q = quantize_delta_norm(norm, rc.delta_bins, rc.delta_max_norm).to(student.device)
    return empty_cue(q, rc, student.config.chunk_len)


def empty_cue(delta_bin: torch.Tensor, rc: Any, chunk_len: int) -> torch.Tensor:
    """The router's cue with no cache (or an empty one): the delta bin's one-hot, zeros, and
    with ``rc.plan_cue`` no plan available (:func:`~ac2vla_rl.models.router.plan_cue`)."""
    cue = cache_cue(delta_bin, rc.delta_bins, None, None, None, None, None)
    if not rc.plan_cue:
        return cue
    return torch.cat((cue, no_plan_cue(cue.shape[0], chunk_len, cue.device)), dim=-1)


def gather_round(
    policy: DAggerPolicy,
    make_env: Any,
    frames: int,
    *,
    seed: int,
    episode_offset: int,
    workers: int = 1,
) -> TensorDictBase:
    """``frames`` closed-loop steps of ``policy`` on the envs ``make_env()`` builds.

    ``workers`` > 1 runs TorchRL's ``MultiSyncCollector`` over that many env processes (the
    policy's weights are shared with them); otherwise one ``Collector``. Returns the frames
    (:data:`FRAME_KEYS` and ``"episode"``: the collector's trajectory id plus
    ``episode_offset``, so ids are unique over rounds), on the CPU.
    """
    from torchrl.collectors import Collector, MultiSyncCollector

    if workers > 1:
        # the workers get the policy's weights through shared memory; passing them as file
        # descriptors fails at spawn here ("bad value(s) in fds_to_keep")
        torch.multiprocessing.set_sharing_strategy("file_system")
        per = -(-frames // workers)
        collector = MultiSyncCollector(
            [make_env] * workers,
            policy,
            frames_per_batch=per * workers,
            total_frames=per * workers,
            cat_results="stack",
        )
    else:
        collector = Collector(
            make_env(),
            policy,
            frames_per_batch=frames,
            total_frames=frames,
            track_traj_ids=True,
        )
    try:
        collector.set_seed(seed)
        policy.reseed(seed)  # after the collector's probe call, which draws noise
        collector.reset()  # the round starts from the state ``seed`` gives
        batch = next(iter(collector))
    finally:
        collector.shutdown()
        _shutdown_weight_sync(collector)
    batch = batch.reshape(-1)[:frames] if workers > 1 else batch
    out = batch.select(*FRAME_KEYS).clone().cpu()
    out["episode"] = batch["collector", "traj_ids"].reshape(-1).cpu() + int(episode_offset)
    return out


def _shutdown_weight_sync(collector: Any) -> None:
    """Shut the collector's weight-sync schemes down now. Left to their ``__del__`` at
    interpreter exit, TorchRL 0.15's shared-memory scheme puts "stop" on a multiprocessing queue,
    whose feeder thread cannot start during finalisation, and the process never exits."""
    schemes = getattr(collector, "_weight_sync_schemes", None) or {}
    for scheme in list(schemes.values()):
        try:
            scheme.shutdown()
        except Exception:  # noqa: BLE001 (best effort: the collector is already shut down)
            pass


def demo_frames(
    demos: TensorDictBase, policy: RoutedVLAPolicy, episode_offset: int, batch_size: int = 256
) -> TensorDictBase:
    """Scripted-expert demo frames (``pixels``, ``proprio``, ``task_id``, ``action`` and an
    episode index, as :func:`ac2vla_rl.demos.load_demos` gives them) as distillation frames:
    ``prev_action`` and ``step_count`` from the episode's actions, ``z_tea`` from the teacher,
    and the cue of an empty cache (no reuse was possible there)."""
    from ac2vla_rl.bc import EPISODE_KEYS

    ep_key = next((k for k in EPISODE_KEYS if k in demos.keys(True)), None)
    if ep_key is None:
        raise ValueError(f"the demos have no episode index (looked for {EPISODE_KEYS})")
    episode = demos[ep_key].reshape(-1).long()
    n = episode.shape[0]
    new = torch.ones(n, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    action = demos["action"].reshape(n, -1).float()
    prev = torch.zeros_like(action)
    prev[1:] = torch.where(new[1:, None], torch.zeros_like(action[1:]), action[:-1])
    idx = torch.arange(n)
    start = torch.cummax(torch.where(new, idx, torch.zeros_like(idx)), 0).values
    step = (idx - start)[:, None]
    teacher, rc = policy.vla, policy.model.router_config
    z = []
    with torch.no_grad():
        for i in range(0, n, batch_size):
            sl = slice(i, i + batch_size)
            z.append(
                teacher.forward_z(
                    demos["pixels"][sl].to(policy.device),
                    demos["proprio"][sl].float().to(policy.device),
                    demos["task_id"][sl].reshape(-1, 1).to(policy.device),
                ).cpu()
            )
    delta = torch.zeros_like(action)
    delta[1:] = torch.where((step[1:] >= 2), prev[1:] - prev[:-1], torch.zeros_like(prev[1:]))
    q = quantize_delta_norm(delta.norm(dim=-1), rc.delta_bins, rc.delta_max_norm)
    return TensorDict(
        {
            "pixels": demos["pixels"].reshape(n, *demos["pixels"].shape[-3:]),
            "proprio": demos["proprio"].reshape(n, -1).float(),
            "task_id": demos["task_id"].reshape(n, 1).long(),
            "prev_action": prev,
            "step_count": step,
            Z_TEACHER: torch.cat(z),
            CUE: empty_cue(q, rc, teacher.config.chunk_len),
            TEACHER_ACTS: torch.ones(n, 1, dtype=torch.bool),
            CACHE_AVAILABLE: torch.zeros(n, 1, dtype=torch.bool),
            Z_CACHED: torch.zeros(n, teacher.config.d_model),
            CHUNK_CACHED: torch.zeros(n, *teacher.config.chunk_shape),
            "episode": episode - episode.min() + int(episode_offset),
        },
        [n],
    )


def make_replay_buffer(
    max_frames: int,
    batch_pairs: int,
    scratch_dir: str | os.PathLike | None = None,
) -> ReplayBuffer:
    """A ``ReplayBuffer`` of frames (``LazyMemmapStorage`` of ``max_frames``, in
    ``scratch_dir``) whose ``SliceSampler`` draws ``batch_pairs`` pairs of consecutive frames
    of one episode (``traj_key="episode"``): ``rb.sample().reshape(batch_pairs, 2)``."""
    return ReplayBuffer(
        storage=LazyMemmapStorage(max_frames, scratch_dir=scratch_dir),
        sampler=SliceSampler(slice_len=2, traj_key="episode", strict_length=True),
        batch_size=2 * batch_pairs,
    )
