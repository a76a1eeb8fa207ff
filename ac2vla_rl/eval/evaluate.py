"""Closed-loop success of a policy checkpoint on registered tasks (the evaluation command).

Installed with the package, it runs from any folder; ``train/evaluate.py`` in the source tree is
the same command (same flags, same outputs)::

    python -m ac2vla_rl.eval.evaluate                           # the shipped teacher, all tasks
    ac2vla-evaluate --tasks Lift --episodes 50 --blind          # the blind check (pixels zeroed)
    ac2vla-evaluate --method chunk-stride --stride 8 --tasks Lift --episodes 20
    ac2vla-evaluate --perturb default                           # the perturbed suite
    ac2vla-evaluate --mode routed --tasks Lift --episodes 2 --max-steps 20 --out-dir /tmp/eval

A routed method (any ``--mode`` but dense, any ``--method`` but ac2, or a ``--router``) also
times the dense teacher on the same observations at every step, interleaved
(``--time-dense``, on by default), and reports the mean step-time ratio as its speed-up.

Writes one JSON summary per task (success rate, Wilson 95% interval, per-episode results) into
``--out-dir`` and prints a table. While a task runs, its finished episodes are logged beside
its summary (``<task>_<tag>.episodes.jsonl``): rerunning the same command after a crash or a
kill resumes each task where it stopped (``--no-resume`` starts over).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

import ac2vla_rl
from ac2vla_rl.cli import explicit_options, parse_options, run_cli
from ac2vla_rl.envs import task_names
from ac2vla_rl.envs.perturbation import resolve_perturbation
from ac2vla_rl.eval.blind import BlindPolicy
from ac2vla_rl.eval.episode_log import file_digest
from ac2vla_rl.eval.success import evaluate_success
from ac2vla_rl.eval.timing import PairedTimedPolicy, TimedPolicy
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.policy.routed import resolve_router

__all__ = ["EvaluateOptions", "cli", "main"]


@dataclass
class EvaluateOptions:
    """Options of the evaluation command (:func:`main`, ``ac2vla-evaluate``,
    ``train/evaluate.py``); each field is a command-line flag."""

    checkpoint: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "policy checkpoint to evaluate"}
    )
    tasks: list[str] = field(default_factory=task_names, metadata={"help": "tasks to evaluate"})
    episodes: int = field(default=50, metadata={"help": "episodes per task"})
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: each task's horizon)"}
    )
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
    compile: bool = field(
        default=False,
        metadata={
            "help": "run the policy through compiled graphs (torch.compile; the first steps of "
            "each worker build them)"
        },
    )
    perturb: str = field(
        default="none",
        metadata={
            "help": "the perturbed suite: none, default (each task's disturbance), or "
            "steps=A-B,cm=LO-HI (the object displaced once, at a step in [A, B], by LO-HI cm)"
        },
    )
    time_dense: bool = field(
        default=True,
        metadata={
            "help": "routed methods: also time the dense teacher on the same observations "
            "(interleaved) and report the speed-up"
        },
    )
    out_dir: str = field(default="runs/eval", metadata={"help": "folder of the JSON summaries"})
    resume: bool = field(
        default=True,
        metadata={
            "help": "resume an interrupted run from the episode logs in --out-dir (a log of "
            "another checkpoint or other options is discarded)"
        },
    )
    router: str | None = field(
        default="default",
        metadata={
            "help": "router checkpoint of the routed modes (default: the shipped router for "
            "the shipped teacher; none: an untrained router)"
        },
    )
    routing: RoutingConfig = field(
        default_factory=lambda: RoutingConfig(mode="dense"),
        metadata={
            "help": "routing options (--mode dense runs DenseVLAPolicy; any other mode, a "
            "router or a method other than ac2 runs RoutedVLAPolicy)"
        },
    )


def main(argv: list[str] | None = None) -> dict[str, dict]:
    """Evaluate as the flags ``argv`` (``sys.argv[1:]`` when ``None``) say; returns the summary
    of each task, by task name. A bad input raises (:func:`cli` turns it into one line)."""
    opts = parse_options(EvaluateOptions, argv, description=__doc__.splitlines()[0])
    for task in opts.tasks:  # a bad disturbance is refused before anything loads
        resolve_perturbation(task, opts.perturb)
    torch.set_num_threads(opts.threads)
    r = opts.routing
    router = resolve_router(opts.router, opts.checkpoint)
    routed = r.mode != "dense" or r.method != "ac2" or opts.router not in (None, "default")
    if routed:
        # a router checkpoint brings its routing options; the flags given override them
        base = RoutedVLAPolicy.from_checkpoint(
            opts.checkpoint,
            opts.router,  # resolved as above; "default" for another teacher warns there
            r if router is None else None,
            ensemble=opts.ensemble,
            compile=opts.compile,
            **explicit_options(EvaluateOptions, argv, r),
        )
        r = base.routing
    else:
        base = DenseVLAPolicy.from_checkpoint(
            opts.checkpoint, ensemble=opts.ensemble, compile=opts.compile
        )
    acting = BlindPolicy(base) if opts.blind else base
    if routed and opts.time_dense:  # latency_ms and reference_latency_ms per step
        dense = DenseVLAPolicy.from_checkpoint(opts.checkpoint, seed=0, compile=opts.compile)
        policy = PairedTimedPolicy(acting, BlindPolicy(dense) if opts.blind else dense)
    else:
        policy = TimedPolicy(acting)  # latency_ms per step
    image_size = base.config.image_size
    tag = ("blind" if opts.blind else "sighted") + ("_ensemble" if opts.ensemble else "")
    if routed:
        tag += f"_{r.method}_{r.mode}"
        if r.method == "chunk-stride":
            tag += f"_k{r.stride}"
    env_kwargs = {}
    if resolve_perturbation(opts.tasks[0], opts.perturb) is not None:
        env_kwargs["perturb"] = opts.perturb
        tag += "_perturbed"
    # what the episodes depend on: a log written under another key is another evaluation's
    resume_key = {
        "checkpoint": file_digest(opts.checkpoint),
        "router": file_digest(router),
        "routing": r.to_dict() if routed else None,
        "blind": opts.blind,
        "ensemble": opts.ensemble,
        "compile": opts.compile,
        "perturb": opts.perturb,
    }
    if routed:  # an untrained router is its config: a log of another one is not resumed
        resume_key["router_config"] = base.model.router_config.to_dict()
    results = {}
    for task in opts.tasks:
        res = evaluate_success(
            policy,
            task,
            episodes=opts.episodes,
            seed=opts.seed,
            image_size=image_size,
            max_steps=opts.max_steps,
            workers=opts.workers,
            json_path=Path(opts.out_dir) / f"{task}_{tag}.json",
            progress=f"{task} {tag}",
            resume_key=resume_key if opts.resume else None,
            env_kwargs=env_kwargs,
        )
        results[task] = res
        lo, hi = res["ci95"]
        print(
            f"{task:13s} {tag}: {res['successes']}/{res['episodes']} = "
            f"{100 * res['success_rate']:.0f}% (95% CI {100 * lo:.0f}-{100 * hi:.0f}%), "
            f"mean length {res['mean_length']:.0f}, {res['wall_s']:.0f} s, "
            f"{res.get('flops_per_step', float('nan')) / 1e6:.0f} MFLOP/step, "
            f"cache hits {100 * res.get('cache_hit_rate', 0.0):.0f}%, "
            f"{res.get('latency_ms', float('nan')):.2f} ms/step"
            + (
                f" (dense {res['reference_latency_ms']:.2f}, speed-up {res['speedup']:.2f}x)"
                if "speedup" in res
                else ""
            )
            + (f", {res['perturbed_episodes']} perturbed" if "perturbed_episodes" in res else "")
            + (f", {resumed} episodes resumed" if (resumed := res.get("resumed_episodes")) else ""),
            flush=True,
        )
    print(json.dumps({t: r["success_rate"] for t, r in results.items()}))
    return results


def cli() -> None:
    """The command line (``ac2vla-evaluate``, ``python -m ac2vla_rl.eval.evaluate``): :func:`main`
    on ``sys.argv``, a bad input reported as one line with exit status 2."""
    run_cli(main, out_flag="--out-dir")


if __name__ == "__main__":
    cli()
