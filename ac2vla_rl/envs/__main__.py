"""Roll a registered task out with random actions and report what the env produced.

Usage::

    python -m ac2vla_rl.envs --task Lift --steps 50 --out rollout.png

Prints the observation keys and shapes, steps/s, and saves the first and last frames side by
side to ``--out`` (a PNG), so a newcomer can check that simulation and rendering work.
"""

from __future__ import annotations

import argparse
import time

import torch

from ac2vla_rl.cli import run_cli
from ac2vla_rl.envs import TASKS, RobosuiteEnv


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="random-action rollout of a registered task")
    parser.add_argument("--task", default="Lift", choices=sorted(TASKS))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="rollout.png", help="PNG of the first and last frames")
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    env = RobosuiteEnv(args.task, image_size=args.image_size)
    env.set_seed(args.seed)
    t0 = time.perf_counter()
    td = env.rollout(args.steps, break_when_any_done=False)
    elapsed = time.perf_counter() - t0
    print(f"task {args.task!r} (task_id {env.task.task_id}): {env.task.instruction!r}")
    for key in ("pixels", "proprio", "object_state", "task_id", "action"):
        print(f"  {key:13s} {tuple(td[key].shape)} {td[key].dtype}")
    print(
        f"{td.shape[0]} steps in {elapsed:.2f} s ({td.shape[0] / elapsed:.1f} steps/s), "
        f"success at any step: {bool(td['next', 'success'].any())}"
    )
    from PIL import Image

    frames = torch.cat([td["pixels"][0], td["next", "pixels"][-1]], dim=-1)
    Image.fromarray(frames.permute(1, 2, 0).numpy()).save(args.out)
    print(f"first and last frames: {args.out}")
    env.close()


if __name__ == "__main__":
    run_cli(main)
