"""Keep only the frames from the move on of a disturbed Lift store collected before the
displacement flag was stored (the store of ``v8d`` in ``docs/research/teacher.md``).

Stores collected since then record the env's ``("next", "perturbed")`` flag, and behaviour
cloning leaves out the frames whose action chunk reacts to a move their image does not show
(:func:`ac2vla_rl.bc.foreshadowing`). Older disturbed Lift stores lack the flag; this finds the
move in the pixels instead: the red cube's centroid jumps by 4-9 px between the frames ``k`` and
``k + 1`` of the step ``k`` that moved it (the largest jump inside ``--window``, if above
``--min-jump`` px). Each episode is written from frame ``k + 1`` on as an episode of its own;
an episode without such a jump is kept whole. Lift only (the cube is the one red object)::

    python experiments/split_at_moves.py --src $DATA/demos_disturbed_lift --out $DATA/demos_dlift_post
"""

from __future__ import annotations

import argparse
import json

import torch

from ac2vla_rl.demos import DemoStore, load_demos


def red_centroids(pixels: torch.Tensor) -> torch.Tensor:
    """``[N, 2]`` (x, y) centroid of the strongly red pixels of each ``[N, 3, H, W]`` frame."""
    p = pixels.float()
    red = ((p[:, 0] > 120) & (p[:, 1] < 80) & (p[:, 2] < 80)).float()
    count = red.sum((1, 2)).clamp(min=1)
    ys = torch.arange(p.shape[-2]).float()
    xs = torch.arange(p.shape[-1]).float()
    cy = (red.sum(2) * ys).sum(1) / count
    cx = (red.sum(1) * xs).sum(1) / count
    return torch.stack([cx, cy], 1)


def move_step(centroids: torch.Tensor, window: tuple[int, int], min_jump: float) -> int | None:
    """The frame ``k`` after which the centroid jumps most inside ``window`` (None: no jump
    above ``min_jump``)."""
    jumps = (centroids[1:] - centroids[:-1]).norm(dim=1)
    lo, hi = window[0], min(window[1] + 1, len(jumps))
    if hi <= lo:
        return None
    k = int(jumps[lo:hi].argmax()) + lo
    return k if float(jumps[k]) > min_jump else None


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--src", required=True, help="a disturbed Lift store (train/collect.py)")
    parser.add_argument("--out", required=True, help="the new store's folder (new or empty)")
    parser.add_argument("--window", type=int, nargs=2, default=[7, 26], help="steps searched")
    parser.add_argument("--min-jump", type=float, default=2.0, help="pixels")
    args = parser.parse_args(argv)
    frames = load_demos(args.src).storage
    frames = frames[: len(frames)]
    centroids = red_centroids(frames["pixels"])
    episode = frames["episode"].reshape(-1)
    out = DemoStore(args.out, pixels_shape=tuple(frames["pixels"].shape[1:]))
    ks = []
    for e in episode.unique().tolist():
        idx = (episode == e).nonzero().reshape(-1)
        k = move_step(centroids[idx], tuple(args.window), args.min_jump)
        start = 0 if k is None else k + 1
        if start < len(idx):
            out.append(frames[idx[start:]], task="Lift", capacity_hint=len(frames))
        if k is not None:
            ks.append(k)
    steps = torch.tensor(ks or [-1])
    summary = {
        "episodes": out.num_episodes,
        "with_move": len(ks),
        "frames": out.frames,
        "dropped_frames": int(len(frames) - out.frames),
        "move_step_min": int(steps.min()),
        "move_step_max": int(steps.max()),
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
