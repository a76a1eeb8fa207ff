"""Recipe: how much a teacher's output moves when it loses tokens or layers, offline, on
demonstration frames (no simulator; about a minute per teacher on one core).

For a seeded sample of frames of a demonstration store, each teacher is run dense and on
subsets of its vision tokens (keep 0.4) of three kinds, and with stochastic depth:

- ``spread``: the first 40% of :func:`~ac2vla_rl.models.router.spread_order` (evenly spread);
- ``random``: uniform random subsets (:func:`~ac2vla_rl.models.vla.random_token_mask`);
- ``content``: the top 40% by a random projection of the tokens
  (:func:`~ac2vla_rl.models.vla.content_token_mask`), the kind of subset the keep scores
  ``<W_v v_i, W_c c>`` alone pick (each token projected onto one direction);
- ``router``: the subsets an untrained router picks (``--router none --mode tokens``, as the
  closed-loop tolerance table runs it; previous action and step index zero). Since 2026-12-20
  it has the per-position logits distillation starts from (``RouterConfig.position_bias``), so
  its subsets are spread ones modulated by content; the figures in
  ``results/teacher_offline_tolerance.json`` were measured before, without them;
- ``layers``: each block skipped with probability 1/3 (about 2 of 6).

It reports, per kind, the relative change of the cognition feature ``|z - z_dense| / |z_dense|``
and the mean squared change of the first action against the dense one (the same DDIM noise),
plus the behaviour-cloning loss (the same timesteps and noise). Run from the repository root::

    python experiments/teacher_offline_tolerance.py --demos $DATA/demos \\
        --teachers shipped=ac2vla_rl/checkpoints/dense_teacher.pt \\
                   v2b=checkpoints/candidates/dense_teacher_v2b.pt \\
        --out results/teacher_offline_tolerance.json
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ac2vla_rl.bc import BCDataset, load_dense_vla
from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.demos import load_demos
from ac2vla_rl.models.router import spread_order
from ac2vla_rl.models.vla import content_token_mask, random_token_mask, stochastic_depth_mask


@dataclass
class OfflineToleranceOptions:
    """Options of ``experiments/teacher_offline_tolerance.py``."""

    demos: str = field(default="", metadata={"help": "demonstration store (train/collect.py)"})
    teachers: list[str] = field(
        default_factory=list, metadata={"help": "teachers as name=checkpoint"}
    )
    frames: int = field(default=128, metadata={"help": "frames sampled from the store"})
    keep: float = field(default=0.4, metadata={"help": "kept share of vision tokens"})
    seed: int = field(default=123, metadata={"help": "seed of the frame sample and the masks"})
    task: str = field(
        default="", metadata={"help": "sample only this task's frames, e.g. PickPlaceCan (all)"}
    )
    by_phase: bool = field(
        default=False,
        metadata={
            "help": "figures per expert phase (APPROACH, GRASP, ...): --frames frames of each "
            "phase the store holds at least 8 frames of, under the teacher's name"
        },
    )
    out: str = field(default="", metadata={"help": "JSON file for the figures (none: print)"})


def task_frames(data: BCDataset, task: str) -> torch.Tensor:
    """Indices of ``data``'s frames of ``task`` (a registered task name; "" for every frame)."""
    if not task:
        return torch.arange(len(data))
    from ac2vla_rl.envs.tasks import get_task

    try:
        task_id = get_task(task).task_id
    except KeyError as err:
        raise ValueError(f"--task {task!r} is not a registered task: {err}") from None
    pool = (data.frames.get("task_id").reshape(-1) == task_id).nonzero()[:, 0]
    if not len(pool):
        raise ValueError(f"the store holds no {task} frames")
    return pool


def phase_groups(data: BCDataset, pool: torch.Tensor, min_frames: int = 8) -> dict:
    """``pool``'s frames by expert phase name (``expert_phase``), the phases with at least
    ``min_frames`` frames, in phase order."""
    from ac2vla_rl.envs.experts import PHASE_KEY, Phase

    if PHASE_KEY not in data.frames.keys():
        raise ValueError(f"--by-phase needs the store's {PHASE_KEY!r} (train/collect.py writes it)")
    phases = data.frames.get(PHASE_KEY).reshape(-1)[pool]
    return {
        Phase(int(p)).name: pool[phases == p]
        for p in phases.unique().tolist()
        if int((phases == p).sum()) >= min_frames
    }


def untrained_router_mask(model, batch, keep: float) -> torch.Tensor:
    """The keep masks ``[B, N_v]`` an untrained router (seed 0) picks on ``batch``."""
    from tensordict import TensorDict

    from ac2vla_rl.keys import TOKEN_MASK
    from ac2vla_rl.models.routing import RoutingConfig
    from ac2vla_rl.policy import RoutedVLAPolicy

    torch.manual_seed(0)
    policy = RoutedVLAPolicy(model, None, RoutingConfig(mode="tokens", keep_ratio=keep), seed=0)
    n = batch["pixels"].shape[0]
    td = TensorDict(
        {
            "pixels": batch["pixels"],
            "proprio": batch["proprio"],
            "task_id": batch["task_id"],
            "prev_action": torch.zeros(n, model.config.action_dim),
            "action_delta_norm": torch.zeros(n, 1),
            "step_count": torch.zeros(n, 1, dtype=torch.long),
        },
        [n],
    )
    return policy(td)[TOKEN_MASK].bool()


def tolerance(model, batch, keep: float, seed: int) -> dict[str, float]:
    """The figures of one teacher on one batch of frames (see the module docstring)."""
    n = batch["pixels"].shape[0]
    V = model.encode_vision(batch["pixels"])
    E, mask = model.embed_text(batch["task_id"])
    tokens, positions, kpm = model.assemble(V, E, mask, batch["proprio"])
    z_dense = model.forward_z(batch["pixels"], batch["proprio"], batch["task_id"])
    n_v, k = V.shape[1], round(keep * V.shape[1])
    spread = torch.zeros(n, n_v, dtype=torch.bool)
    spread[:, spread_order(model.config.grid)[:k]] = True
    gen = torch.Generator().manual_seed(seed)
    masks = {
        "spread": spread,
        "random": random_token_mask(n, n_v, keep, gen),
        "content": content_token_mask(V, keep, gen),
        "router": untrained_router_mask(model, batch, keep),
    }
    feats = {
        kind: model.compacted_z(V, E, mask, batch["proprio"], m)[0] for kind, m in masks.items()
    }
    layer_mask = stochastic_depth_mask(n, model.config.n_layers, 1 / 3, gen, "uniform")
    feats["layers"] = model.gated_z(tokens, positions, kpm, layer_mask)[0]
    first = model.sample_actions(z_dense, torch.Generator().manual_seed(seed))[:, 0]
    target = batch["action_chunk"][:, 0]
    out = {"action_error_dense": float((first - target).pow(2).mean())}
    for kind, z in feats.items():
        action = model.sample_actions(z, torch.Generator().manual_seed(seed))[:, 0]
        out[f"z_change_{kind}"] = float(
            (z - z_dense).norm(dim=-1).mean() / z_dense.norm(dim=-1).mean()
        )
        out[f"action_change_{kind}"] = float((action - first).pow(2).mean())
    loss_gen = lambda: torch.Generator().manual_seed(seed)  # noqa: E731
    out["loss_dense"] = float(model.loss(batch, loss_gen()))
    out["loss_random"] = float(
        model.loss(batch, loss_gen(), token_drop=1.0, token_keep=(keep, keep), cells=False)
    )
    out["loss_layers"] = float(
        model.loss(batch, loss_gen(), layer_drop=1 / 3, layer_drop_schedule="uniform")
    )
    return {key: round(value, 4) for key, value in out.items()}


def main(argv: list[str] | None = None) -> dict:
    opts = parse_options(
        OfflineToleranceOptions,
        sys.argv[1:] if argv is None else argv,
        description=__doc__.splitlines()[0],
    )
    if not opts.demos or not opts.teachers:
        raise ValueError("--demos and --teachers (name=checkpoint ...) are required")
    models = {}
    for spec in opts.teachers:
        name, _, path = spec.partition("=")
        models[name] = load_dense_vla(path).eval()
    chunk_len = next(iter(models.values())).config.chunk_len
    data = BCDataset.from_source(load_demos(opts.demos), chunk_len=chunk_len)
    gen = torch.Generator().manual_seed(opts.seed)
    pool = task_frames(data, opts.task)
    groups = phase_groups(data, pool) if opts.by_phase else {"all": pool}
    batches = {
        group: data.get(idx[torch.randint(0, len(idx), (opts.frames,), generator=gen)])
        for group, idx in groups.items()
    }
    results = {}
    for name, model in models.items():
        with torch.no_grad():
            figures = {g: tolerance(model, b, opts.keep, opts.seed) for g, b in batches.items()}
        results[name] = figures if opts.by_phase else figures["all"]
        print(name, json.dumps(results[name]), flush=True)
    if opts.out:
        Path(opts.out).parent.mkdir(parents=True, exist_ok=True)
        meta = {"demos": opts.demos, "frames": opts.frames, "keep": opts.keep, "seed": opts.seed}
        meta["task"] = opts.task or "all"
        meta["by_phase"] = opts.by_phase
        Path(opts.out).write_text(json.dumps({"options": meta, "teachers": results}, indent=2))
    return results


if __name__ == "__main__":
    run_cli(main, out_flag="--out")
