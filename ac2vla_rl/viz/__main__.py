"""Rerun recordings from the command line: record closed-loop episodes, or replay stored rollouts.

Usage::

    python -m ac2vla_rl.viz record --task Lift --mode dense --episodes 2 --out run.rrd
    python -m ac2vla_rl.viz record --task Lift --mode dense routed --router router.pt --spawn
    python -m ac2vla_rl.viz record --task Lift --save-rollouts rollouts   # also keep the data
    python -m ac2vla_rl.viz record --task Lift --perturb default          # the perturbed suite
    python -m ac2vla_rl.viz rollouts --out replay.rrd                     # replay stored rollouts
    rerun run.rrd                                                         # open a recording

``record`` runs the shipped dense teacher (``ac2vla_rl.DEFAULT_TEACHER``, ``--mode dense``) or the
routed policy (``--mode routed|cache|tokens|layers``, with ``--router``) in closed loop and writes
the recording (``--spawn`` opens a viewer instead). Several ``--mode`` values go into one
recording, one viewer tab and entity-path prefix each. ``FILE`` replays a stored rollout: a
memmapped TensorDict folder (``td.memmap(folder)``, or the folder ``--save-rollouts`` writes, one
sub-folder per mode) or a ``torch.save``'d TensorDict ``.pt`` file (read with
``weights_only=True``: pickled payloads are refused);
it writes ``FILE.rrd`` unless ``--out`` or ``--spawn`` is given.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import torch

import ac2vla_rl
from ac2vla_rl.cli import explicit_options, parse_options, run_cli
from ac2vla_rl.envs.perturbation import PERTURB_HELP
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy.routed import resolve_router


@dataclass
class RecordOptions:
    """Options of ``python -m ac2vla_rl.viz record``; each field is a command-line flag."""

    task: str = field(default="Lift", metadata={"help": "registered task to run"})
    mode: list[str] = field(
        default_factory=lambda: ["dense"],
        metadata={"help": "policy modes: dense, routed, cache, tokens, layers (several: compare)"},
    )
    episodes: int = field(default=2, metadata={"help": "episodes per mode"})
    seed: int = field(default=10_000, metadata={"help": "base seed (episode i: seed + i)"})
    out: str = field(default="run.rrd", metadata={"help": "recording file to write"})
    spawn: bool = field(default=False, metadata={"help": "open a Rerun viewer instead of --out"})
    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "dense teacher checkpoint"}
    )
    router: str | None = field(
        default="default",
        metadata={
            "help": "router checkpoint of the routed modes (default: the shipped router for "
            "the shipped teacher; none: an untrained router)"
        },
    )
    routing: RoutingConfig = field(
        default_factory=RoutingConfig,
        metadata={
            "help": "routing options of the routed modes (a router checkpoint's own, replaced "
            "by the flags given)",
            "skip": ["mode"],
        },
    )
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: the task's horizon)"}
    )
    save_rollouts: str | None = field(
        default=None, metadata={"help": "also store the rollouts here (one folder per mode)"}
    )
    threads: int = field(default=2, metadata={"help": "torch threads"})
    perturb: str = field(default="none", metadata={"help": PERTURB_HELP})


@dataclass
class ReplayOptions:
    """Options of ``python -m ac2vla_rl.viz FILE``; each field is a command-line flag."""

    file: str = field(default="", metadata={"help": "stored rollout (folder or .pt file)"})
    out: str | None = field(
        default=None, metadata={"help": "recording file to write (none: FILE.rrd)"}
    )
    spawn: bool = field(default=False, metadata={"help": "open a Rerun viewer instead of --out"})


def main(argv: list[str] | None = None) -> dict:
    """Entry point of ``python -m ac2vla_rl.viz`` (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return {}
    if argv[0] == "record":
        from ac2vla_rl.viz.record import make_policy, record

        opts = parse_options(RecordOptions, argv[1:], description="record closed-loop episodes")
        torch.set_num_threads(opts.threads)
        overrides = explicit_options(RecordOptions, argv[1:], opts.routing)
        router = resolve_router(opts.router, opts.teacher)
        policies = {
            mode: make_policy(
                mode,
                opts.teacher,
                router if mode != "dense" else None,
                routing=opts.routing if router is None else None,
                seed=opts.seed,
                **overrides,
            )
            for mode in dict.fromkeys(opts.mode)
        }
        results = record(
            opts.task,
            policies,
            episodes=opts.episodes,
            seed=opts.seed,
            out=opts.out,
            spawn=opts.spawn,
            max_steps=opts.max_steps,
            save_rollouts=opts.save_rollouts,
            perturb=opts.perturb,
        )
        for mode, res in results.items():
            print(
                f"{opts.task} {mode}: {sum(res['successes'])}/{len(res['successes'])} successes, "
                f"lengths {res['lengths']}, {res['wall_s']:.1f} s",
                flush=True,
            )
        print("viewer spawned" if opts.spawn else f"recording: {opts.out} (open: rerun {opts.out})")
        return results
    from ac2vla_rl.viz.record import default_replay_out, replay

    file, rest = argv[0], argv[1:]
    opts = parse_options(ReplayOptions, ["--file", file, *rest], description="replay a rollout")
    steps = replay(opts.file, out=opts.out, spawn=opts.spawn)
    print(", ".join(f"{m}: {n} steps" for m, n in steps.items()))
    if not opts.spawn:
        out = opts.out or default_replay_out(opts.file)
        print(f"recording: {out} (open: rerun {out})")
    return steps


if __name__ == "__main__":
    run_cli(main)
