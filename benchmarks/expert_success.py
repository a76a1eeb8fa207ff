"""Success rate of the scripted experts: N seeded episodes per task, no images.

Runs :func:`ac2vla_rl.demos.collect_demos` with ``dry_run=True`` (the same collector path as
``train/collect.py --dry-run``) and prints one line per task, then the summary JSON.

Examples::

    python benchmarks/expert_success.py --episodes 50             # collection noise (0.5)
    python benchmarks/expert_success.py --episodes 50 --noise 0   # the deterministic expert
"""

from __future__ import annotations

import argparse
import json

import torch

from ac2vla_rl.demos import collect_demos
from ac2vla_rl.envs.tasks import task_names

__all__ = ["main"]


def main(argv: list[str] | None = None) -> dict:
    """Measure and print the experts' success per task; return the summary."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=task_names(), help="tasks to run")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task")
    parser.add_argument("--noise", type=float, default=0.5, help="expert noise scale")
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    parser.add_argument("--workers", type=int, default=1, help="env processes")
    parser.add_argument("--json", default=None, help="also write the summary to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    summary = collect_demos(
        None,
        tasks=args.tasks,
        episodes_per_task=args.episodes,
        workers=args.workers,
        seed=args.seed,
        noise=args.noise,
        dry_run=True,
        progress=False,
    )
    print(f"expert success, {args.episodes} episodes per task, noise {args.noise}:")
    for task, c in summary["tasks"].items():
        ok = c["attempts"] - c["failures"]
        mean_len = c["frames"] / max(c["attempts"], 1)
        print(
            f"  {task:<13} {ok:>3}/{c['attempts']:<3} = {c['success_rate']:.0%}"
            f"   mean length {mean_len:.0f} steps"
        )
    print(f"  ({summary['env_frames']} env steps in {summary['wall_time_s']:.0f} s)")
    print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
