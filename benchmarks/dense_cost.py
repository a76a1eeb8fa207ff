"""Per-step cost of the dense VLA at batch 1: latency (median) and FLOPs, split by stage.

Prints, side by side in one run: the latency of a full policy step and of each stage (vision,
backbone, head; "other" = the rest of the step: text lookup, proprio, sequence assembly,
tensordict I/O), the FLOPs counted by ``FlopCounterMode`` and the analytic estimate with their
ratio, and each stage's share of FLOPs and of latency.

    python benchmarks/dense_cost.py                      # default config, 2 threads
    python benchmarks/dense_cost.py --threads 1 --repeats 100
    python benchmarks/dense_cost.py --checkpoint checkpoints/dense.pt
    python benchmarks/dense_cost.py --set n_layers=6 --set head_layers=2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from ac2vla_rl.models import VLAConfig, dense_step_flops, measure_flops
from ac2vla_rl.policy import DenseVLAPolicy


def median_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int) -> dict[str, float]:
    """Median latency (ms) of each function, timed round-robin so that load from other
    processes (the machine may be shared) falls on all stages alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) * 1e3 for name, t in times.items()}


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        name, _, value = item.partition("=")
        out[name] = json.loads(value) if value[:1] in '0123456789-[{tf"' else value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--repeats", type=int, default=50, help="timed rounds (each stage once per round)"
    )
    parser.add_argument("--warmup", type=int, default=10, help="untimed repeats first")
    parser.add_argument("--task-id", type=int, default=2, help="task id (sets the text length)")
    parser.add_argument("--checkpoint", default=None, help="policy checkpoint (else random init)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a VLAConfig field (repeatable)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.checkpoint:
        policy = DenseVLAPolicy.from_checkpoint(args.checkpoint, seed=0)
    else:
        policy = DenseVLAPolicy(config=VLAConfig(**parse_overrides(args.set)), seed=0)
    policy.eval()
    model, cfg = policy.model, policy.config
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (1, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8)
    proprio = torch.randn(1, cfg.proprio_dim)
    task_id = torch.tensor([[args.task_id]])
    td = TensorDict({"pixels": pixels[0], "proprio": proprio[0], "task_id": task_id[0]}, [])

    with torch.no_grad():
        V = model.encode_vision(pixels)
        E, mask = model.embed_text(task_id)
        tokens, positions, kpm = model.assemble(V, E, mask, proprio)
        z = model.backbone(tokens, positions, kpm)[:, -1]
        n_text = tokens.shape[1] - V.shape[1] - 2

        stages = {
            "vision": lambda: model.encode_vision(pixels),
            "backbone": lambda: model.backbone(tokens, positions, kpm),
            "head": lambda: model.sample_actions(z, g),
            "step": lambda: policy(td.clone()),
        }
        lat = median_ms(stages, args.repeats, args.warmup)
        lat["other"] = max(0.0, lat["step"] - lat["vision"] - lat["backbone"] - lat["head"])

        counted = {
            "vision": measure_flops(model.encode_vision, pixels),
            "backbone": measure_flops(model.backbone, tokens, positions, kpm),
            "head": measure_flops(model.sample_actions, z, g),
        }
        counted["step"] = measure_flops(policy, td.clone())
        counted["other"] = (
            counted["step"] - counted["vision"] - counted["backbone"] - counted["head"]
        )
    analytic = dense_step_flops(cfg, n_text=n_text)
    analytic["step"] = analytic.pop("total")

    print(
        f"config: d={cfg.d_model} L={cfg.n_layers} heads={cfg.n_heads} tokens={tokens.shape[1]} "
        f"(vision {cfg.n_vision}, text {n_text}, proprio 1, cognition 1); head width "
        f"{cfg.head_width} x {cfg.head_layers} blocks, {cfg.ddim_steps} DDIM steps"
    )
    print(
        f"threads={args.threads} repeats={args.repeats} (median), batch 1, "
        f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters"
    )
    print(
        f"{'stage':<10}{'latency ms':>12}{'lat share':>11}{'FLOPs counted':>16}"
        f"{'FLOPs analytic':>16}{'ratio':>8}{'FLOP share':>12}"
    )
    for name in ("vision", "backbone", "head", "other", "step"):
        c, a = counted[name], analytic[name]
        ratio = f"{c / a:.3f}" if a else "-"
        print(
            f"{name:<10}{lat[name]:>12.2f}{lat[name] / lat['step']:>11.1%}{c / 1e6:>14.1f} M"
            f"{a / 1e6:>14.1f} M{ratio:>8}{c / counted['step']:>12.1%}"
        )
    print(f"GFLOP/s at batch 1: {counted['step'] / lat['step'] / 1e6:.1f}")


if __name__ == "__main__":
    main()
