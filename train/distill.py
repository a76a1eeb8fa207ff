"""Distil the router from the dense teacher, then compare dense and routed in closed loop.

    python train/distill.py                       # the embedded default (about 10 min, 2 cores)
    python train/distill.py --out runs/long --rounds 6 --frames-per-round 2000 \\
        --steps-per-round 600 --tasks Lift Stack PickPlaceCan Door
    torchrun --nproc_per_node 2 train/distill.py --out runs/ddp   # data-parallel training

The default loads the shipped teacher, gathers 3 DAgger rounds of 600 Lift frames (the teacher
acts in round 0, the routed student afterwards), trains the router 150 steps per round on pairs
of consecutive frames, then runs 10 seeded Lift episodes (seeds 10000-10009) of the dense
teacher, of the routed student at the default budgets (keep ratio 0.4, tau_cache 0.2, layers
gated by the router) and of an untrained router at the same budgets. Every option is a flag (``--help``). The run folder (``--out``) receives
``router.pt``, ``trainer.pt`` (resumable: rerun the same command after a crash), ``rounds/``,
``metrics.json``, ``summary.md``, ``loss.png`` and ``episodes.rrd`` (``rerun episodes.rrd``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.distill import DistillOptions, distill
from ac2vla_rl.distill.report import compare_closed_loop, record_episodes, write_report
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy


@dataclass
class DistillArgs:
    """Options of ``train/distill.py``: the distillation's, then the closing evaluation's."""

    distill: DistillOptions = field(
        default_factory=DistillOptions, metadata={"help": "distillation options"}
    )
    eval_tasks: list[str] = field(
        default_factory=lambda: ["Lift"], metadata={"help": "tasks of the closing evaluation"}
    )
    eval_episodes: int = field(
        default=10, metadata={"help": "episodes per task and method (0: no evaluation)"}
    )
    eval_seed: int = field(
        default=10_000, metadata={"help": "base seed of the evaluation (the teacher's reported)"}
    )
    eval_workers: int = field(default=2, metadata={"help": "evaluation worker processes"})
    eval_untrained: bool = field(
        default=True,
        metadata={"help": "also evaluate an untrained router at the same routing options"},
    )
    record: bool = field(
        default=True, metadata={"help": "write episodes.rrd: one episode per method"}
    )


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    args = parse_options(DistillArgs, argv, description=__doc__.splitlines()[0])
    opts = args.distill
    result = distill(opts)
    if result.rank != 0:
        return {}
    student = result.policy
    dense = DenseVLAPolicy.from_checkpoint(opts.teacher, seed=opts.seed, device=opts.device)
    policies = {"dense": dense, "routed": student}
    methods = {}
    if args.eval_episodes > 0:
        evaluated = dict(policies)
        if args.eval_untrained:
            torch.manual_seed(opts.seed)
            evaluated["untrained"] = RoutedVLAPolicy.from_checkpoint(
                opts.teacher, None, opts.routing, seed=opts.seed, device=opts.device
            )
        methods = compare_closed_loop(
            evaluated,
            args.eval_tasks,
            args.eval_episodes,
            args.eval_seed,
            workers=args.eval_workers,
            progress=opts.progress,
            image_size=student.config.image_size,
        )
    if args.record:
        record_episodes(result.out / "episodes.rrd", args.eval_tasks[0], policies, args.eval_seed)
    options = {"distill": opts.to_dict(), **{k: v for k, v in vars(args).items() if k != "distill"}}
    metrics, summary = write_report(
        result.out, methods, result.history, options, time.perf_counter() - start
    )
    print(summary, flush=True)
    return metrics


if __name__ == "__main__":
    run_cli(main)
