"""How cost grows as work grows: dense against routed latency on random-weight teachers.

From a base configuration (the shipped teacher's shape: width 192, depth 6, 100 vision tokens
at 84 px, batch 1) one axis changes at a time: width (``--widths``), depth (``--depths``), vision
tokens (``--images``: 84 px = 100 tokens, 160 px = 400) and env batch (``--batches``), plus the
largest configuration (``--largest``). For each, a random-weight teacher is timed against its
routed policy at fixed budgets: an untrained router, keep ratio 0.4, a third of the layers
skipped, no cache (``mode="tokens+layers"``, so that the share does not depend on how often a
random input's key repeats). Dense and routed alternate, ``--repeats`` rounds of ``--steps``
steps on the same random observations; latency is the median over rounds of the mean step time.

Printed per configuration: dense and routed ms per step, FLOPs share (counted), speed-up,
the limit 1 / share, and speed-up x share (1.0 would be the limit: how close the routed
step's time is to its share of the FLOPs). Writes ``--json`` and a PNG plot (``--plot``).

    python benchmarks/scaling.py                                    # eager, 2 threads
    python benchmarks/scaling.py --compile --json results/speed/scaling.json \\
        --plot results/speed/scaling.png
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from ac2vla_rl.keys import FLOPS
from ac2vla_rl.models import DenseVLA, VLAConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy


def config(width: int, depth: int, image: int) -> VLAConfig:
    """The teacher's shape with ``width`` (32-wide heads, as the teacher's 192 / 6), ``depth``
    layers and ``image`` px (patch 8: 84 px -> 100 tokens, 160 px -> 400)."""
    return VLAConfig(d_model=width, n_heads=max(1, width // 32), n_layers=depth, image_size=image)


def observations(cfg: VLAConfig, batch: int, steps: int) -> list[TensorDict]:
    g = torch.Generator().manual_seed(0)
    out = []
    for t in range(steps):
        px = torch.randint(
            0, 256, (batch, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8, generator=g
        )
        out.append(
            TensorDict(
                {
                    "pixels": px,
                    "proprio": torch.randn(batch, cfg.proprio_dim, generator=g),
                    "task_id": torch.zeros(batch, 1, dtype=torch.long),
                    "prev_action": torch.rand(batch, 7, generator=g) * 2 - 1,
                    "action_delta_norm": torch.rand(batch, 1, generator=g),
                    "step_count": torch.full((batch, 1), t, dtype=torch.long),
                },
                [batch],
            )
        )
    return out


def timed_pass(policy, frames: list[TensorDict]) -> tuple[float, float]:
    """Mean seconds per step and mean counted FLOPs per sample over the frames."""
    total, flops = 0.0, 0.0
    for frame in frames:
        td = frame.clone()
        t0 = time.perf_counter()
        out = policy(td)
        total += time.perf_counter() - t0
        flops += float(out[FLOPS].mean())
    return total / len(frames), flops / len(frames)


def measure(cfg: VLAConfig, batch: int, args) -> dict[str, float]:
    torch.manual_seed(0)
    teacher = DenseVLA(cfg).eval()
    dense = DenseVLAPolicy(teacher, seed=0, compile=args.compile)
    routed = RoutedVLAPolicy(
        teacher,
        seed=0,
        compile=args.compile,
        mode="tokens+layers",
        keep_ratio=0.4,
        num_layers_skipped=cfg.n_layers // 3,
    )
    frames = observations(cfg, batch, args.steps)
    for pol in (dense, routed):  # warm-up (builds the compiled graphs)
        timed_pass(pol, frames[:2])
    times = {"dense": [], "routed": []}
    flops = {}
    for r in range(args.repeats):
        order = [("dense", dense), ("routed", routed)]
        if r % 2:
            order.reverse()
        for name, pol in order:
            pol.reset_noise(0)
            t, f = timed_pass(pol, frames)
            times[name].append(t)
            flops[name] = f
    d, r = (statistics.median(times[k]) * 1e3 for k in ("dense", "routed"))
    share = flops["routed"] / flops["dense"]
    return {
        "width": cfg.d_model,
        "depth": cfg.n_layers,
        "tokens": cfg.n_vision,
        "batch": batch,
        "dense_ms": d,
        "routed_ms": r,
        "dense_gflop": flops["dense"] / 1e9,
        "flops_share": share,
        "speedup": d / r,
        "limit": 1 / share,
        "speedup_x_share": d / r * share,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[192, 384, 768, 1024])
    parser.add_argument("--depths", type=int, nargs="+", default=[6, 12, 24])
    parser.add_argument("--images", type=int, nargs="+", default=[84, 160])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument(
        "--largest",
        type=int,
        nargs=4,
        default=[1024, 24, 84, 1],
        metavar=("WIDTH", "DEPTH", "IMAGE", "BATCH"),
        help="the largest configuration timed (the grid varies one axis of the base at a time)",
    )
    parser.add_argument("--steps", type=int, default=6, help="steps per timed pass")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="time the compiled policies")
    parser.add_argument("--json", default=None)
    parser.add_argument("--plot", default=None, help="PNG of speed-up x share per config")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    base = (192, 6, 84, 1)
    grid = [base]
    grid += [(w, 6, 84, 1) for w in args.widths]
    grid += [(192, d, 84, 1) for d in args.depths]
    grid += [(192, 6, i, 1) for i in args.images]
    grid += [(192, 6, 84, b) for b in args.batches]
    grid.append(tuple(args.largest))
    seen, rows = set(), []
    print(
        f"{'width':>5s} {'depth':>5s} {'tokens':>6s} {'batch':>5s} {'dense ms':>9s} "
        f"{'routed ms':>9s} {'GFLOP':>7s} {'share':>6s} {'speed-up':>8s} {'limit':>6s} "
        f"{'x share':>7s}",
        flush=True,
    )
    for w, d, img, b in grid:
        if (w, d, img, b) in seen:
            continue
        seen.add((w, d, img, b))
        row = measure(config(w, d, img), b, args)
        rows.append(row)
        print(
            f"{w:5d} {d:5d} {row['tokens']:6d} {b:5d} {row['dense_ms']:9.2f} "
            f"{row['routed_ms']:9.2f} {row['dense_gflop']:7.2f} {100 * row['flops_share']:5.1f}% "
            f"{row['speedup']:7.2f}x {row['limit']:5.2f}x {row['speedup_x_share']:7.2f}",
            flush=True,
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        x = [r["dense_gflop"] for r in rows]
        ax.scatter(x, [r["speedup_x_share"] for r in rows])
        for r in rows:
            ax.annotate(
                f"{r['width']}w {r['depth']}L {r['tokens']}t b{r['batch']}",
                (r["dense_gflop"], r["speedup_x_share"]),
                fontsize=7,
            )
        ax.axhline(1.0, color="grey", lw=0.5)
        ax.set_xscale("log")
        ax.set_xlabel("dense GFLOP per sample and step")
        ax.set_ylabel("speed-up x FLOPs share (1 = the limit)")
        ax.set_title(f"routed (keep 0.4, 1/3 of layers skipped) vs dense, {args.threads} threads")
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
