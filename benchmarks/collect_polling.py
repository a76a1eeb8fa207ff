"""The cost of polling the collector one step at a time, as single-worker collection does.

``collect_demos`` with one worker runs its TorchRL ``Collector`` with ``frames_per_batch=1``,
so that nothing runs past an episode's end before the next episode's seeded reset (what makes
a killed and resumed collection store the episodes an uninterrupted one stores). This script
measures what that costs against ``frames_per_batch=64``: the same scripted-expert episodes
(the same env, seeds and rendering as ``train/collect.py``), complete trajectories yielded one
at a time, in interleaved rounds. It prints each setting's median time per frame and their
ratio.

Usage::

    python benchmarks/collect_polling.py                 # Lift, 84 px, 5 rounds x 3 episodes
    python benchmarks/collect_polling.py --task Door --rounds 7 --episodes 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from functools import partial
from pathlib import Path

import torch


def frames_per_batch_cost(
    task: str, image_size: int, frames_per_batch: int, episodes: int, seed: int
) -> tuple[float, int]:
    """Seconds per frame over ``episodes`` complete expert trajectories (collector built and
    warmed up by one trajectory first, outside the timing), and the frames timed."""
    from torchrl.collectors import Collector

    from ac2vla_rl.demos import _expert_env
    from ac2vla_rl.envs.experts import ScriptedExpert

    env_fn = partial(_expert_env, task, image_size, True, seed, {})
    collector = Collector(
        env_fn,
        ScriptedExpert(task, noise=0.5, seed=seed),
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
        auto_register_policy_transforms=False,
    )
    try:
        batches = iter(collector)
        collector.set_seed(seed)
        collector.reset()
        next(batches)  # warm-up
        frames = 0
        start = time.perf_counter()
        for _ in range(episodes):
            frames += next(batches).numel()
        return (time.perf_counter() - start) / frames, frames
    finally:
        collector.shutdown()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per setting and round")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=None, help="also write the result as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    settings = (1, 64)
    per_frame: dict[int, list[float]] = {s: [] for s in settings}
    for r in range(args.rounds):
        order = settings if r % 2 == 0 else settings[::-1]  # alternate which runs first
        for s in order:
            sec, frames = frames_per_batch_cost(
                args.task, args.image_size, s, args.episodes, seed=1000 + r
            )
            per_frame[s].append(sec)
            print(f"round {r}: frames_per_batch={s}: {1e3 * sec:.2f} ms/frame ({frames} frames)")
    med = {s: statistics.median(v) for s, v in per_frame.items()}
    ratios = [a / b for a, b in zip(per_frame[1], per_frame[64], strict=True)]
    result = {
        "task": args.task,
        "image_size": args.image_size,
        "rounds": args.rounds,
        "episodes_per_round": args.episodes,
        "ms_per_frame": {str(s): 1e3 * m for s, m in med.items()},
        "ratio_median": statistics.median(ratios),
        "ratios": ratios,
    }
    print(
        f"frames_per_batch=1: {1e3 * med[1]:.2f} ms/frame, frames_per_batch=64: "
        f"{1e3 * med[64]:.2f} ms/frame; per-round ratio median {result['ratio_median']:.3f}"
    )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
