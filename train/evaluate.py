"""Closed-loop success of a policy checkpoint on registered tasks (thin: options -> ac2vla_rl.eval).

    python train/evaluate.py                                   # the shipped teacher, all tasks
    python train/evaluate.py --tasks Lift --episodes 50 --blind  # the blind check (pixels zeroed)

Writes one JSON summary per task (success rate, Wilson 95% interval, per-episode results) into
``--out-dir`` and prints a table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

import ac2vla_rl
from ac2vla_rl.cli import parse_options
from ac2vla_rl.envs import task_names
from ac2vla_rl.eval import BlindPolicy, evaluate_success
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy


@dataclass
class EvaluateOptions:
    """Options of ``train/evaluate.py``; each field is a command-line flag."""

    checkpoint: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "policy checkpoint to evaluate"}
    )
    tasks: list[str] = field(default_factory=task_names, metadata={"help": "tasks to evaluate"})
    episodes: int = field(default=50, metadata={"help": "episodes per task"})
    seed: int = field(
        default=10_000,
        metadata={"help": "base seed (episode i: seed + i; demos were collected from seed 0)"},
    )
    workers: int = field(default=1, metadata={"help": "episode worker processes"})
    threads: int = field(default=2, metadata={"help": "torch threads (per worker: 1)"})
    blind: bool = field(default=False, metadata={"help": "zero the images (the blind check)"})
    ensemble: bool = field(
        default=False, metadata={"help": "CogACT adaptive ensembling of overlapping chunks"}
    )
    out_dir: str = field(default="runs/eval", metadata={"help": "folder of the JSON summaries"})
    mode: str = field(
        default="dense",
        metadata={
            "help": "dense (DenseVLAPolicy) or a routed mode: routed, cache, tokens, layers, "
            "or a '+' combination (RoutedVLAPolicy)"
        },
    )
    method: str = field(
        default="ac2",
        metadata={
            "help": "routing method: ac2, visual-only, fastv-style, visual-similarity-cache, "
            "static-layer-drop"
        },
    )
    router: str | None = field(
        default=None, metadata={"help": "router checkpoint (none: an untrained router)"}
    )
    keep_ratio: float = field(default=0.4, metadata={"help": "vision tokens kept when pruning"})
    tau_cache: float = field(default=0.2, metadata={"help": "cache reuse request threshold"})
    layers_skipped: int | None = field(
        default=None,
        metadata={"help": "force this many layers skipped per step (none: the router's gates)"},
    )


def main(argv: list[str] | None = None) -> dict[str, dict]:
    opts = parse_options(EvaluateOptions, argv, description=__doc__.splitlines()[0])
    torch.set_num_threads(opts.threads)
    routed = opts.mode != "dense" or opts.router is not None or opts.method != "ac2"
    if routed:
        base = RoutedVLAPolicy.from_checkpoint(
            opts.checkpoint,
            opts.router,
            mode=opts.mode,
            method=opts.method,
            keep_ratio=opts.keep_ratio,
            tau_cache=opts.tau_cache,
            num_layers_skipped=opts.layers_skipped,
            ensemble=opts.ensemble,
        )
    else:
        base = DenseVLAPolicy.from_checkpoint(opts.checkpoint, ensemble=opts.ensemble)
    policy = BlindPolicy(base) if opts.blind else base
    image_size = base.config.image_size
    tag = ("blind" if opts.blind else "sighted") + ("_ensemble" if opts.ensemble else "")
    if routed:
        tag += f"_{opts.method}_{opts.mode}"
    results = {}
    for task in opts.tasks:
        res = evaluate_success(
            policy,
            task,
            episodes=opts.episodes,
            seed=opts.seed,
            image_size=image_size,
            workers=opts.workers,
            json_path=Path(opts.out_dir) / f"{task}_{tag}.json",
        )
        results[task] = res
        lo, hi = res["ci95"]
        print(
            f"{task:13s} {tag}: {res['successes']}/{res['episodes']} = "
            f"{100 * res['success_rate']:.0f}% (95% CI {100 * lo:.0f}-{100 * hi:.0f}%), "
            f"mean length {res['mean_length']:.0f}, {res['wall_s']:.0f} s, "
            f"{res.get('flops_per_step', float('nan')) / 1e6:.0f} MFLOP/step, "
            f"cache hits {100 * res.get('cache_hit_rate', 0.0):.0f}%",
            flush=True,
        )
    print(json.dumps({t: r["success_rate"] for t, r in results.items()}))
    return results


if __name__ == "__main__":
    main()
