"""The distillation loop: DAgger rounds of gathering, router training, resumable checkpoints.

:func:`distill` runs :class:`DistillOptions` end to end into a run folder:

1. load the frozen teacher and build the routed student (a new router, or ``init_router``);
2. for each round: gather ``frames_per_round`` closed-loop frames
   (:func:`~ac2vla_rl.distill.gather.gather_round`; the teacher acts with probability
   ``beta`` per episode: 1.0 in the first ``teacher_rounds`` rounds, then decaying linearly to
   ``final_beta``), store them as ``rounds/round_NNN`` (a memmapped TensorDict written
   atomically), then train the router ``steps_per_round`` steps on pairs of consecutive frames
   from the replay buffer (:func:`train_step`);
3. write ``router.pt``.

Resuming: ``trainer.pt`` (router, optimiser, step, history) is written atomically every
``checkpoint_every`` steps and at the end of each round. A restarted run with the same options
reloads it, rebuilds the replay buffer from the stored rounds (a round being gathered when the
run was killed is gathered again, from the same seed and router), and draws each step's batch
and noise from generators seeded by ``(seed, step)``: it ends with the same router as an
uninterrupted run.

Scale-out: ``workers`` > 1 gathers with TorchRL's ``MultiSyncCollector``; under ``torchrun``
(``WORLD_SIZE`` > 1) rank 0 gathers, every rank draws the same global batch and trains on its
share of the pairs, and the router's gradients are all-reduced and averaged as DDP does
(``torch.distributed``, gloo on CPU, NCCL on GPU), which equals one process on the whole batch
up to float rounding.

Examples:
    >>> from ac2vla_rl.distill.trainer import DistillOptions
    >>> opts = DistillOptions(rounds=2, steps_per_round=10)
    >>> [opts.beta(r) for r in range(2)]
    [1.0, 0.0]
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

import ac2vla_rl
from ac2vla_rl.diskspace import check_free_space
from ac2vla_rl.distill.gather import (
    CACHE_AVAILABLE,
    CHUNK_CACHED,
    CUE,
    Z_CACHED,
    Z_TEACHER,
    DAggerPolicy,
    demo_frames,
    gather_round,
    make_replay_buffer,
)
from ac2vla_rl.distill.losses import (
    LossWeights,
    action_distill_loss,
    budget_gate_loss,
    budget_labels,
    feature_distill_loss,
    flops_target_loss,
    gripper_change_weights,
    layer_budget_loss,
    reuse_gate_loss,
    reuse_labels,
    temporal_loss,
    token_budget_loss,
    total_loss,
)
from ac2vla_rl.distill.student import LAYER_RELAXATIONS, TOKEN_RELAXATIONS, student_forward
from ac2vla_rl.models.checkpoint import load_checkpoint, save_checkpoint
from ac2vla_rl.models.config import dataclass_from_dict
from ac2vla_rl.models.router import RouterConfig
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy.routed import RoutedVLAPolicy
from ac2vla_rl.safe_load import load_tensordict_folder

__all__ = [
    "TRAIN_ONLY",
    "DistillOptions",
    "DistillResult",
    "distill",
    "train_step",
    "trained_parameters",
]

#: which router parameters a run trains (``DistillOptions.train_only``)
TRAIN_ONLY = ("all", "budget")


@dataclass
class DistillOptions:
    """Options of a distillation run (``train/distill.py``: each field is a flag)."""

    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "frozen dense teacher checkpoint"}
    )
    out: str = field(default="runs/distill", metadata={"help": "run folder"})
    tasks: list[str] = field(
        default_factory=lambda: ["Lift"], metadata={"help": "tasks gathered (round-robin)"}
    )
    rounds: int = field(default=3, metadata={"help": "DAgger rounds (gather, then train)"})
    frames_per_round: int = field(default=600, metadata={"help": "closed-loop frames per round"})
    steps_per_round: int = field(default=150, metadata={"help": "router updates per round"})
    teacher_rounds: int = field(
        default=1, metadata={"help": "first rounds in which the teacher always acts"}
    )
    final_beta: float = field(
        default=0.0, metadata={"help": "teacher-acts probability in the last round"}
    )
    batch_pairs: int = field(
        default=16, metadata={"help": "pairs of consecutive frames per update"}
    )
    lr: float = field(default=1e-3, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=0.0, metadata={"help": "AdamW weight decay"})
    grad_clip: float = field(default=1.0, metadata={"help": "gradient-norm clip (0: off)"})
    noise_draws: int = field(
        default=2, metadata={"help": "noisy chunks x_t per frame for the action distillation"}
    )
    token_relaxation: str = field(
        default="st", metadata={"help": f"token gates in training: {', '.join(TOKEN_RELAXATIONS)}"}
    )
    layer_relaxation: str = field(
        default="st", metadata={"help": f"layer gates in training: {', '.join(LAYER_RELAXATIONS)}"}
    )
    layer_run_fraction: float = field(
        default=1.0, metadata={"help": "layer budget: share of layers the gates should run"}
    )
    reuse_tolerance: float = field(
        default=0.05,
        metadata={
            "help": "reuse is good when the cached z moves the teacher's chunk by less than "
            "this (mean absolute action difference)"
        },
    )
    flops_target: float | None = field(
        default=None,
        metadata={
            "help": "hold the mean expected FLOPs share of the gathered frames to this "
            "(lambda_flops; none: off), so the router spends per step as each needs"
        },
    )
    reuse_actions: int = field(
        default=4,
        metadata={
            "help": "reuse='latest': reuse is good when the next this many actions of the last "
            "plan are within --reuse-tolerance of the teacher's fresh chunk"
        },
    )
    perturb: str = field(
        default="none",
        metadata={
            "help": "gathering envs' disturbance: none, default (the perturbed suite), or "
            "steps=A-B,cm=LO-HI (the reuse gate learns where a displaced object needs a re-plan)"
        },
    )
    budget_gate: bool = field(
        default=False,
        metadata={
            "help": "give the router the token budget gate (a new router, or the initial one "
            "when it has none) and supervise it (lambda_full, budget_tolerance)"
        },
    )
    budget_tolerance: float = field(
        default=0.02,
        metadata={
            "help": "token budget gate: a frame needs every token when its pruned z is farther "
            "than this from the teacher's (relative squared error)"
        },
    )
    train_only: str = field(
        default="all",
        metadata={
            "help": "router parameters trained: all, or budget (the token budget gate's head "
            "alone; the other gates stay as they are)"
        },
    )
    gripper_weight: float = field(
        default=0.0,
        metadata={
            "help": "extra weight of the distillation terms on frames where the teacher's "
            "chunk turns the gripper (0: off)"
        },
    )
    weights: LossWeights = field(default_factory=LossWeights, metadata={"help": "loss weights"})
    routing: RoutingConfig = field(
        default_factory=lambda: RoutingConfig(
            token_weighting="cells", cache_max_age=3, hit_chunk="stored"
        ),
        metadata={"help": "routing options of the student"},
    )
    hidden: int = field(default=128, metadata={"help": "router hidden width"})
    position_bias: bool = field(
        default=True,
        metadata={
            "help": "a new router's learned per-position token logits, initialised to keep "
            "tokens spread over the image"
        },
    )
    init_router: str | None = field(
        default=None, metadata={"help": "start from this router checkpoint (none: a new one)"}
    )
    hash_bits: int | None = field(
        default=8,
        metadata={
            "help": "cache key: sign bits of the vision hash, set on the new or initial router "
            "(none: the router's own)"
        },
    )
    delta_max_norm: float | None = field(
        default=2.0,
        metadata={
            "help": "cache key: top of the Quant(||Delta a||) bins, set on the new or initial "
            "router (none: the router's own)"
        },
    )
    demos: str | None = field(
        default=None, metadata={"help": "also train on these scripted-expert demos"}
    )
    workers: int = field(default=1, metadata={"help": "env processes gathering"})
    checkpoint_every: int = field(default=50, metadata={"help": "trainer checkpoint every N steps"})
    seed: int = field(default=0, metadata={"help": "seed of gathering, batches and noise"})
    threads: int | None = field(default=2, metadata={"help": "torch threads (none: default)"})
    device: str = field(default="cpu", metadata={"help": 'device ("cpu", "cuda")'})
    image_size: int | None = field(
        default=None, metadata={"help": "env image size (none: the teacher's)"}
    )
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit while gathering (none: horizon)"}
    )
    progress: bool = field(default=True, metadata={"help": "progress bars"})

    def __post_init__(self) -> None:
        for name in ("rounds", "frames_per_round", "batch_pairs", "noise_draws", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.steps_per_round < 0 or self.checkpoint_every < 1:
            raise ValueError("steps_per_round must be >= 0 and checkpoint_every >= 1")
        if self.token_relaxation not in TOKEN_RELAXATIONS:
            raise ValueError(
                f"token_relaxation {self.token_relaxation!r}; accepted: {TOKEN_RELAXATIONS}"
            )
        if self.layer_relaxation not in LAYER_RELAXATIONS:
            raise ValueError(
                f"layer_relaxation {self.layer_relaxation!r}; accepted: {LAYER_RELAXATIONS}"
            )
        if not 0.0 <= self.final_beta <= 1.0 or not 0.0 < self.layer_run_fraction <= 1.0:
            raise ValueError("final_beta must be in [0, 1] and layer_run_fraction in (0, 1]")
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        if self.train_only not in TRAIN_ONLY:
            raise ValueError(f"train_only {self.train_only!r}; accepted: {', '.join(TRAIN_ONLY)}")
        if self.train_only == "budget" and not self.budget_gate:
            raise ValueError("train_only 'budget' needs budget_gate (the head it trains)")
        if self.budget_tolerance <= 0:
            raise ValueError(f"budget_tolerance must be > 0, got {self.budget_tolerance}")
        if self.flops_target is not None and not 0.0 < self.flops_target <= 1.0:
            raise ValueError(f"flops_target must be in (0, 1] or None, got {self.flops_target}")
        if self.reuse_actions < 1:
            raise ValueError(f"reuse_actions must be >= 1, got {self.reuse_actions}")
        if not self.routing.uses_router:
            raise ValueError(
                f"method {self.routing.method!r} has no router to distil; use ac2 or visual-only"
            )

    @property
    def total_steps(self) -> int:
        return self.rounds * self.steps_per_round

    def beta(self, round_index: int) -> float:
        """The teacher-acts probability of a round (1.0 for the first ``teacher_rounds``, then
        linear down to ``final_beta`` in the last round)."""
        if round_index < self.teacher_rounds:
            return 1.0
        frac = (round_index - self.teacher_rounds + 1) / (self.rounds - self.teacher_rounds)
        return 1.0 + frac * (self.final_beta - 1.0)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "routing": self.routing.to_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DistillOptions:
        data = dict(data)
        data["weights"] = LossWeights(**data["weights"])
        data["routing"] = RoutingConfig.from_dict(data["routing"])
        return dataclass_from_dict(cls, data)


#: options that may differ between a run and its resumption (they do not change the result)
_RESUMABLE = {"progress", "threads", "workers", "checkpoint_every", "out", "device"}


@dataclass
class DistillResult:
    """What :func:`distill` returns: the trained student, the loss history (one dict per step),
    the run folder, the wall time and this process's rank (0 without ``torchrun``)."""

    policy: RoutedVLAPolicy
    history: list[dict[str, float]]
    out: Path
    wall_s: float
    rank: int = 0


def _world() -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _barrier(world: int) -> None:
    if world > 1:
        import torch.distributed as dist

        dist.barrier()


def make_student(opts: DistillOptions) -> RoutedVLAPolicy:
    """The routed student over the frozen teacher, with a new router (or ``init_router``), its
    cache key rekeyed to ``hash_bits`` / ``delta_max_norm`` when given."""
    overrides = opts.routing.to_dict()
    if opts.budget_gate:  # the initial router may not have the head yet: added below
        overrides["tau_full"] = 1.0
    if opts.init_router is not None:
        policy = RoutedVLAPolicy.from_checkpoint(
            opts.teacher, opts.init_router, device=opts.device, seed=opts.seed, **overrides
        )
    else:
        torch.manual_seed(opts.seed)
        rc = RouterConfig(
            hidden=opts.hidden,
            position_bias=opts.position_bias,
            budget_gate=opts.budget_gate,
            plan_cue=opts.routing.reuse == "latest",  # the plan's age and the scene's change
        )
        policy = RoutedVLAPolicy.from_checkpoint(
            opts.teacher, None, device=opts.device, seed=opts.seed, router_config=rc, **overrides
        )
    policy.model.rekey(hash_bits=opts.hash_bits, delta_max_norm=opts.delta_max_norm)
    if opts.budget_gate:
        model = policy.model
        model.router.add_budget_gate()
        model.router_config = model.router.config
        model.routing = model.routing.replace(tau_full=opts.routing.tau_full)
        model._check(model.routing, model.config)
    return policy


def trained_parameters(router: torch.nn.Module, train_only: str) -> list[torch.nn.Parameter]:
    """The router parameters a run trains (``DistillOptions.train_only``): all of them, or the
    token budget gate's head alone (then the others are frozen: ``requires_grad`` False)."""
    if train_only == "all":
        return list(router.parameters())
    if router.budget_head is None:
        raise ValueError("train_only 'budget' needs a router with the token budget gate")
    keep = set(map(id, router.budget_head.parameters()))
    for p in router.parameters():
        p.requires_grad_(id(p) in keep)
    return list(router.budget_head.parameters())


def _teacher_chunks(
    teacher, z: torch.Tensor, noise: torch.Tensor, steps: int | None
) -> torch.Tensor:
    with torch.no_grad():
        return teacher.head.sample(z, steps=steps, noise=noise)


def train_step(
    policy: RoutedVLAPolicy,
    pairs: TensorDictBase,
    opts: DistillOptions,
    generator: torch.Generator,
    *,
    shard: slice | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of one batch of ``pairs`` ``[P, 2]`` (frames ``t - 1`` and ``t`` of one episode):
    ``L = L_distill + L_reg + L_temp`` over both frames of each pair. ``generator`` draws the
    noisy chunks (on the whole batch, before ``shard`` selects this process's pairs). Returns
    the loss and its terms (floats). A term whose weight is 0 is not computed (so a run that
    trains the token budget gate alone skips the teacher's chunks)."""
    routed, teacher = policy.model, policy.vla
    weights = opts.weights
    cfg, r, dev = policy.config, policy.routing, policy.device
    p = pairs.shape[0]
    n_draw = opts.noise_draws
    chunk_shape = (p, 2, cfg.chunk_len, cfg.action_dim)
    ddim_noise = torch.randn(chunk_shape, generator=generator)
    t = torch.randint(0, cfg.diffusion_steps, (p, 2, n_draw), generator=generator)
    eps_noise = torch.randn((p, 2, n_draw, cfg.chunk_len, cfg.action_dim), generator=generator)
    if shard is not None:
        pairs, ddim_noise, t, eps_noise = (
            pairs[shard],
            ddim_noise[shard],
            t[shard],
            eps_noise[shard],
        )
        p = pairs.shape[0]
    frames = pairs.reshape(-1).to(dev)  # [2P]: pair k is rows 2k (t - 1), 2k + 1 (t)
    z_tea = frames[Z_TEACHER].float()
    # the teacher's chunks from each frame's z, with the pair's shared DDIM noise
    shared = ddim_noise[:, :1].expand(-1, 2, -1, -1).reshape(2 * p, cfg.chunk_len, -1).to(dev)
    use_eps = weights.lambda_eps != 0
    use_reuse = weights.lambda_reuse != 0 and "cache" in routed.axes
    chunks = None
    if use_eps or use_reuse or opts.gripper_weight > 0:
        chunks = _teacher_chunks(teacher, z_tea, shared, policy.ddim_steps).reshape(
            p, 2, *shared.shape[1:]
        )
    out = student_forward(
        routed,
        frames["pixels"],
        frames["proprio"].float(),
        frames["task_id"].reshape(-1, 1),
        frames["prev_action"].float(),
        frames["step_count"].reshape(-1, 1),
        frames[CUE].float(),
        token_relaxation=opts.token_relaxation,
        layer_relaxation=opts.layer_relaxation,
    )
    w = None
    if opts.gripper_weight > 0:
        prev = frames["prev_action"].float()
        w = gripper_change_weights(
            chunks.reshape(2 * p, *chunks.shape[2:]), prev, opts.gripper_weight
        )
    terms = {"z": feature_distill_loss(out.z, z_tea, w)}
    if use_eps:
        # action distillation on shared noisy chunks x_t (the teacher's own chunk, noised at t)
        head = teacher.head
        ab = head.alphas_cumprod[t.reshape(-1).to(dev)][:, None, None]
        clean = chunks.reshape(2 * p, 1, cfg.chunk_len, -1).expand(-1, n_draw, -1, -1)
        clean = clean.reshape(-1, cfg.chunk_len, cfg.action_dim)
        x_t = ab.sqrt() * clean + (1 - ab).sqrt() * eps_noise.reshape(clean.shape).to(dev)
        t_flat = t.reshape(-1).to(dev)
        z_stu_rep = out.z.repeat_interleave(n_draw, dim=0)
        with torch.no_grad():
            eps_tea = head.net(x_t, t_flat, z_tea.repeat_interleave(n_draw, dim=0))
        eps_stu = head.net(x_t, t_flat, z_stu_rep)
        terms["eps"] = action_distill_loss(
            eps_stu, eps_tea, None if w is None else w.repeat_interleave(n_draw)
        )
    if out.token_scores is not None:
        terms["tokens"] = token_budget_loss(out.token_scores, float(_keep_share(r, cfg)))
    if out.layer_probs is not None:
        terms["layers"] = layer_budget_loss(out.layer_probs, opts.layer_run_fraction)
    if out.p_cache is not None and use_reuse and r.reuse == "latest":
        # frame t's reuse label: the last plan's chunk, advanced to t (what a reuse executes),
        # against the teacher's fresh chunk at t, over the next reuse_actions actions; only
        # where a plan was available (elsewhere nothing can be reused)
        m = opts.reuse_actions
        stored = frames[CHUNK_CACHED].float().reshape(p, 2, *chunks.shape[2:])[:, 1]
        available = frames[CACHE_AVAILABLE].reshape(p, 2)[:, 1].bool()
        good = reuse_labels(stored[:, :m], chunks[:, 1, :m], opts.reuse_tolerance)
        p_now = out.p_cache.reshape(p, 2, 1)[:, 1]
        if bool(available.any()):
            terms["reuse"] = reuse_gate_loss(p_now[available], good[available])
    elif out.p_cache is not None and use_reuse:
        # frame t's reuse label: where its key was in the student's cache, the cached feature
        # it would reuse (however old); elsewhere the previous frame's fresh feature (what a
        # reuse written one step before would give)
        cached_now = frames[Z_CACHED].float().reshape(p, 2, -1)[:, 1]
        available = frames[CACHE_AVAILABLE].reshape(p, 2)[:, 1].bool()
        reused = torch.where(available[:, None], cached_now, z_tea.reshape(p, 2, -1)[:, 0])
        chunk_reused = _teacher_chunks(
            teacher, reused, shared.reshape(p, 2, *shared.shape[1:])[:, 1], policy.ddim_steps
        )
        good = reuse_labels(chunk_reused, chunks[:, 1], opts.reuse_tolerance)
        terms["reuse"] = reuse_gate_loss(out.p_cache.reshape(p, 2, 1)[:, 1], good)
    share = None
    if opts.flops_target is not None:
        share = _expected_share(routed, frames, out, policy.ddim_steps)
        terms["flops"] = flops_target_loss(share, opts.flops_target)
    if out.p_full is not None:
        needs_full = budget_labels(out.z, z_tea, opts.budget_tolerance)
        terms["full"] = budget_gate_loss(out.p_full, needs_full)
    gates = {"cache": out.p_cache, "tokens": out.token_scores, "layers": out.layer_probs}
    gates = {k: v for k, v in gates.items() if v is not None}
    if gates:
        now = {k: v.reshape(p, 2, -1)[:, 1] for k, v in gates.items()}
        before = {k: v.reshape(p, 2, -1)[:, 0] for k, v in gates.items()}
        terms["temp"] = temporal_loss(now, before)
    loss = total_loss(terms, opts.weights)
    stats = {k: float(v.detach()) for k, v in terms.items()}
    stats["loss"] = float(loss.detach())
    if share is not None:
        stats["flops_share"] = float(share.detach().mean())
    if "full" in terms:
        stats["needs_full"] = float(needs_full.mean())
        stats["asks_full"] = float((out.p_full >= 0.5).float().mean())
    if out.p_cache is not None and use_reuse:
        if r.reuse == "latest":  # the labels of the frames where a plan was available
            stats["good_reuse"] = float(good[available].mean()) if bool(available.any()) else 0.0
        else:
            stats["good_reuse"] = float(good.mean())
        stats["available"] = float(available.float().mean())
    return loss, stats


def _expected_share(routed, frames: TensorDictBase, out, ddim_steps: int | None) -> torch.Tensor:
    """The frames' expected FLOPs shares under the student's gates: a reuse where one was
    possible (the recorded lookup found a plan or key) with the reuse gate's probability."""
    p_reuse = None
    if out.p_cache is not None:
        available = frames[CACHE_AVAILABLE].reshape(-1, 1).to(out.p_cache.dtype)
        p_reuse = out.p_cache * available
    p_full = out.p_full if routed.routing.tau_full < 1.0 else None
    return routed.expected_flops_share(
        frames["task_id"].reshape(-1, 1), p_reuse, p_full, out.layer_probs, ddim_steps
    )


def _keep_share(routing: RoutingConfig, cfg) -> float:
    from ac2vla_rl.models.compaction import keep_count

    return keep_count(cfg.n_vision, routing.keep) / cfg.n_vision


def _save_round(frames: TensorDictBase, folder: Path) -> None:
    """Write a round's frames as a memmapped TensorDict folder, atomically (a temporary folder,
    then a rename)."""
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    check_free_space(folder.parent, frames.bytes(), what="a stored round")  # not SIGBUS later
    frames.memmap(tmp)
    os.replace(tmp, folder)


def _load_round(folder: Path) -> TensorDictBase:
    return load_tensordict_folder(folder, what="stored distillation round").clone()


def _extend(buffer, data: TensorDictBase, scratch: Path, max_frames: int) -> None:
    """``buffer.extend(data)``; before its memmap storage is laid out (the first extend), check
    the scratch folder's disk has room for all ``max_frames`` frames (an ``OSError`` now, not a
    ``SIGBUS`` once the disk fills)."""
    if len(buffer) == 0 and data.shape[0]:
        per_frame = data.bytes() / data.shape[0]
        check_free_space(scratch, int(per_frame * max_frames), what="the replay buffer")
    buffer.extend(data)


def _checkpoint(path: Path, policy, optimizer, step: int, round_done: int, opts, history) -> None:
    save_checkpoint(
        path,
        "distill_trainer",
        config=policy.model.router.config.to_dict(),
        state_dict=policy.model.router.state_dict(),
        metadata={"options": opts.to_dict()},
        trainer={
            "step": step,
            "rounds_trained": round_done,
            "optimizer": optimizer.state_dict(),
            "history": history,
        },
    )


def _check_resume(saved: dict[str, Any], opts: DistillOptions, path: Path) -> None:
    mine, theirs = opts.to_dict(), dict(saved)
    try:  # an option added since the run was saved counts at its default
        theirs = DistillOptions.from_dict(theirs).to_dict()
    except (TypeError, ValueError, KeyError):
        pass
    diff = sorted(k for k in mine if k not in _RESUMABLE and mine[k] != theirs.get(k))
    if diff:
        raise ValueError(
            f"cannot resume {str(path)!r}: these options differ from the run's: "
            f"{', '.join(diff)} (use another --out, or the same options)"
        )


def _progress(iterable=None, **kw):
    from tqdm.auto import tqdm

    return tqdm(iterable, **kw)


def distill(opts: DistillOptions) -> DistillResult:
    """Run the distillation described by ``opts`` (module docstring) and return the student."""
    start = time.perf_counter()
    rank, world = _world()
    if world > 1 and opts.device == "cuda":  # one GPU per process
        opts = DistillOptions.from_dict(
            {**opts.to_dict(), "device": f"cuda:{os.environ.get('LOCAL_RANK', 0)}"}
        )
    if opts.threads is not None:
        torch.set_num_threads(opts.threads)
    out = Path(opts.out)
    rounds_dir = out / "rounds"
    rounds_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "trainer.pt"
    policy = make_student(opts)
    router = policy.model.router
    router.train()
    params = trained_parameters(router, opts.train_only)
    optimizer = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    step, rounds_trained, history = 0, 0, []
    if ckpt_path.is_file():
        saved = load_checkpoint(ckpt_path, "distill_trainer")
        _check_resume(saved["metadata"]["options"], opts, ckpt_path)
        router.load_state_dict(saved["state_dict"])
        optimizer.load_state_dict(saved["trainer"]["optimizer"])
        step = int(saved["trainer"]["step"])
        rounds_trained = int(saved["trainer"]["rounds_trained"])
        history = list(saved["trainer"]["history"])
    image_size = opts.image_size or policy.config.image_size
    max_frames = opts.rounds * opts.frames_per_round
    stored: list[TensorDictBase] = []
    if opts.demos is not None:
        demo_dir = rounds_dir / "demos"
        if not demo_dir.exists() and rank == 0:
            from ac2vla_rl.demos import load_demos

            rb = load_demos(opts.demos)
            data = rb[:]
            _save_round(demo_frames(data, policy, episode_offset=10**9), demo_dir)
        _barrier(world)
        stored.append(_load_round(demo_dir))
        max_frames += stored[-1].shape[0]
    scratch = out / "buffer" / f"rank{rank}"  # rebuilt from the stored rounds at every start
    if scratch.exists():
        shutil.rmtree(scratch)
    buffer = make_replay_buffer(max_frames, opts.batch_pairs, scratch_dir=scratch)
    for data in stored:
        _extend(buffer, data, scratch, max_frames)
    per_round = opts.steps_per_round
    for r in range(opts.rounds):
        folder = rounds_dir / f"round_{r:03d}"
        if not folder.exists():
            if rank == 0:
                # the router as it was when this round started: a resumed run gathers the
                # same frames (the trainer checkpoint at each round's end holds it)
                frames = _gather(policy, opts, r, image_size)
                _save_round(frames, folder)
            _barrier(world)
        _extend(buffer, _load_round(folder), scratch, max_frames)
        if r < rounds_trained:
            continue
        bar = None
        if opts.progress and rank == 0:
            bar = _progress(total=per_round, desc=f"train round {r}", initial=step - r * per_round)
        router.train()
        while step < (r + 1) * per_round:
            t0 = time.perf_counter()
            torch.manual_seed(opts.seed * 1_000_003 + step)  # the SliceSampler's draws
            pairs = buffer.sample().reshape(opts.batch_pairs, 2)
            gen = torch.Generator().manual_seed(opts.seed * 1_000_003 + step + 7)
            shard = None
            if world > 1:
                per = opts.batch_pairs // world
                shard = slice(rank * per, (rank + 1) * per)
            loss, stats = train_step(policy, pairs, opts, gen, shard=shard)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:
                _average_gradients(router, world)
            if opts.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, opts.grad_clip)
            optimizer.step()
            step += 1
            stats.update(
                step=step, round=r, samples_per_s=2 * opts.batch_pairs / (time.perf_counter() - t0)
            )
            history.append(stats)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    loss=f"{stats['loss']:.4f}", samples_s=f"{stats['samples_per_s']:.0f}"
                )
            if rank == 0 and step % opts.checkpoint_every == 0 and step < (r + 1) * per_round:
                _checkpoint(ckpt_path, policy, optimizer, step, r, opts, history)
        if bar is not None:
            bar.close()
        if rank == 0:
            _checkpoint(ckpt_path, policy, optimizer, step, r + 1, opts, history)
        rounds_trained = r + 1
    router.eval()
    if rank == 0:
        policy.save_router(
            out / "router.pt",
            metadata={"distill_options": opts.to_dict(), "steps": step},
        )
    _barrier(world)
    return DistillResult(policy, history, out, time.perf_counter() - start, rank)


def _average_gradients(module: torch.nn.Module, world: int) -> None:
    """Data parallelism as DDP does it: all-reduce (sum) each gradient over the processes and
    divide by their number (every process then takes the same optimiser step)."""
    import torch.distributed as dist

    for p in module.parameters():
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad /= world


def _gather(policy: RoutedVLAPolicy, opts: DistillOptions, r: int, image_size: int):
    """One round's frames, over the tasks round-robin (frames split evenly)."""
    from functools import partial

    policy.eval()
    dagger = DAggerPolicy(policy, beta=opts.beta(r), seed=opts.seed)
    parts = []
    n_tasks = len(opts.tasks)
    per_task = [opts.frames_per_round // n_tasks] * n_tasks
    per_task[0] += opts.frames_per_round - sum(per_task)
    offset = r * 10_000_000
    for i, (task, frames) in enumerate(zip(opts.tasks, per_task, strict=True)):
        if frames == 0:
            continue
        make_env = partial(
            _make_gather_env,
            task,
            image_size,
            opts.max_steps,
            policy.model.cache_slots,
            policy.config.d_model,
            policy.config.chunk_shape,
            opts.perturb,
        )
        seed = opts.seed + 1000 * r + 100 * i
        t0 = time.perf_counter()
        part = gather_round(
            dagger,
            make_env,
            frames,
            seed=seed,
            episode_offset=offset + i * 1_000_000,
            workers=opts.workers,
        )
        if opts.progress:
            dt = time.perf_counter() - t0
            teacher = float(part[("distill", "teacher_acts")].float().mean())
            print(
                f"gather round {r} {task}: {frames} frames in {dt:.0f} s ({frames / dt:.0f}/s), "
                f"beta {opts.beta(r):.2f}, teacher acted on {100 * teacher:.0f}%",
                flush=True,
            )
        parts.append(part)
    policy.model.router.train()
    return torch.cat(parts)


def _make_gather_env(task, image_size, max_steps, slots, dim, chunk_shape, perturb="none"):
    from ac2vla_rl.eval.success import make_eval_env
    from ac2vla_rl.transforms import CognitionCacheTransform

    kw = {} if perturb in (None, "none") else {"perturb": perturb}
    env = make_eval_env(task, image_size=image_size, max_steps=max_steps, **kw)
    env.append_transform(
        CognitionCacheTransform(slots=slots, feature_dim=dim, chunk_shape=chunk_shape)
    )
    return env
