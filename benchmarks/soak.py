"""Soak: many closed-loop evaluation episodes in one process, with memory sampled.

Runs ``--episodes`` episodes of the routed policy (the shipped teacher and router, ``ac2`` at
its defaults; ``--mode dense`` for the teacher) through one TorchRL ``Collector``, the way the
evaluation command does (``ac2vla_rl.eval.success``), and after every episode samples the
process's resident memory (RSS, after ``gc.collect()``) and its open file descriptors. Prints
the RSS growth after warm-up, ``(RSS at the end - RSS after --warmup episodes) / RSS after
warm-up`` (issue 16's target: below 5%), the fitted slope in KiB per episode, and the change in
open file descriptors; writes every sample to ``--out`` (JSON) and a plot beside it.

Usage::

    python benchmarks/soak.py                          # 200 Lift episodes, routed, seeds 20000+
    python benchmarks/soak.py --episodes 20 --warmup 5 --max-steps 30 --out /tmp/soak.json
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch


def _rss_mib() -> float:
    """Resident memory of this process (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _fds() -> int:
    return len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else -1


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200, help="episodes in all")
    parser.add_argument("--warmup", type=int, default=20, help="episodes before the baseline")
    parser.add_argument("--task", default="Lift", help="registered task")
    parser.add_argument("--mode", default="routed", help="policy mode: routed or dense")
    parser.add_argument("--seed", type=int, default=20_000, help="episode i is seeded seed + i")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default="results/reliability/soak.json", help="JSON output")
    args = parser.parse_args(argv)
    if not 0 <= args.warmup < args.episodes:
        parser.error(f"--warmup must be in [0, --episodes), got {args.warmup}")

    import ac2vla_rl
    from ac2vla_rl.eval.success import _run_episodes
    from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

    torch.set_num_threads(args.threads)
    if args.mode == "dense":
        policy = DenseVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
    else:
        policy = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, mode=args.mode, seed=0)
    samples: list[dict] = []
    start = time.perf_counter()

    def on_episode(index: int, result) -> None:
        gc.collect()
        samples.append(
            {
                "episode": index,
                "rss_mib": _rss_mib(),
                "fds": _fds(),
                "success": bool(result[0]),
                "length": int(result[1]),
                "wall_s": round(time.perf_counter() - start, 2),
            }
        )
        if len(samples) % 10 == 0:
            s = samples[-1]
            print(
                f"episode {len(samples)}/{args.episodes}: RSS {s['rss_mib']:.1f} MiB, "
                f"{s['fds']} fds, {s['wall_s']:.0f} s",
                flush=True,
            )

    gc.collect()
    rss_start = _rss_mib()
    _run_episodes(
        policy,
        args.task,
        range(args.episodes),
        args.seed,
        dict(image_size=policy.config.image_size, pixels=True, max_steps=args.max_steps),
        on_episode=on_episode,
    )
    base = samples[args.warmup - 1] if args.warmup else {"rss_mib": rss_start, "fds": _fds()}
    end = samples[-1]
    after = samples[args.warmup :]
    xs = [s["episode"] for s in after]
    ys = [s["rss_mib"] for s in after]
    slope = statistics.linear_regression(xs, ys).slope if len(after) >= 2 else 0.0
    result = {
        "task": args.task,
        "mode": args.mode,
        "episodes": args.episodes,
        "warmup": args.warmup,
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "max_steps": args.max_steps,
        "rss_start_mib": round(rss_start, 1),
        "rss_after_warmup_mib": round(base["rss_mib"], 1),
        "rss_end_mib": round(end["rss_mib"], 1),
        "rss_max_after_warmup_mib": round(max(ys), 1),
        "rss_growth_after_warmup": (end["rss_mib"] - base["rss_mib"]) / base["rss_mib"],
        "rss_slope_kib_per_episode": slope * 1024,
        "fds_after_warmup": base["fds"],
        "fds_end": end["fds"],
        "successes": sum(s["success"] for s in samples),
        "steps": sum(s["length"] for s in samples),
        "wall_s": end["wall_s"],
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "torch": torch.__version__,
        "command": " ".join(["python", "benchmarks/soak.py", *sys.argv[1:]]),
        "samples": samples,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    _plot(result, out.with_suffix(".png"))
    print(
        f"RSS growth after {args.warmup} warm-up episodes: "
        f"{100 * result['rss_growth_after_warmup']:+.2f}% "
        f"({result['rss_after_warmup_mib']:.1f} -> {result['rss_end_mib']:.1f} MiB; max "
        f"{result['rss_max_after_warmup_mib']:.1f}); slope "
        f"{result['rss_slope_kib_per_episode']:+.1f} KiB/episode; open fds "
        f"{result['fds_after_warmup']} -> {result['fds_end']}; "
        f"{result['successes']}/{args.episodes} successes, {result['wall_s']:.0f} s",
        flush=True,
    )
    return result


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = [s["episode"] + 1 for s in result["samples"]]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(eps, [s["rss_mib"] for s in result["samples"]], lw=1.2)
    ax.axvline(result["warmup"], color="grey", ls="--", lw=0.8, label="end of warm-up")
    ax.axhline(1.05 * result["rss_after_warmup_mib"], color="red", ls=":", lw=0.8, label="+5%")
    ax.set_xlabel("episode")
    ax.set_ylabel("RSS (MiB)")
    ax.set_title(
        f"soak: {result['episodes']} {result['task']} episodes ({result['mode']}), "
        f"growth {100 * result['rss_growth_after_warmup']:+.2f}%"
    )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
