"""Per-step latency and FLOPs of the dense teacher vs each routed mode and baseline, in one run.

An untrained router is forced to the paper's budgets: keep ratio 0.4 (max pruning 0.6), a fixed
number of layers skipped (``--layers-skipped``, default 2 of 6), tau_cache = 0.2 (an untrained
router's p_cache is 0.5, so it requests reuse at every step and hits whenever the cache key
matches). Every method replays the same recorded closed-loop observation sequence (the dense
teacher on Lift, ``--steps`` steps, with the action context of that run) with its own cache
state, and the methods are timed round-robin, ``--repeats`` rounds, so machine noise falls on
all alike; latency is the median over rounds of each round's mean per-step policy time (a mean
within a round, because cache hits make step times bimodal: the mean is what a closed loop
pays). FLOPs are the policies' own counts
(``("route", "flops")``, checked against ``FlopCounterMode`` on one step of each method).

Also prints the cache key's hash rates on real frames: stability under tiny feature noise, how
often consecutive frames and frames 20 steps apart share a hash, and the share of pairs of
first frames of different episodes (different scenes) whose hashes differ.

    python benchmarks/routed_cost.py                    # 2 threads, 60 steps, 5 rounds
    python benchmarks/routed_cost.py --threads 1 --repeats 9 --json runs/routed_cost.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch.utils.flop_counter import FlopCounterMode

import ac2vla_rl
from ac2vla_rl.eval import make_eval_env
from ac2vla_rl.keys import CACHE, CACHE_HIT, CONTEXT_KEYS, FLOPS, LAYER_MASK, TOKEN_MASK
from ac2vla_rl.models.cache import vision_hash, vision_pool
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

#: what the policies read of a recorded step (the routed ones also the action context)
KEEP = ("pixels", "proprio", "task_id", *CONTEXT_KEYS)


def record(teacher_path: str, task: str, steps: int, seed: int) -> list[TensorDictBase]:
    """Observations of one closed-loop dense episode (reset at its end)."""
    env = make_eval_env(task)
    env.set_seed(seed)
    policy = DenseVLAPolicy.from_checkpoint(teacher_path, seed=seed)
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    env.close()
    return [td[t].select(*KEEP).clone() for t in range(td.shape[0])]


def episode_firsts(task: str, seeds: list[int]) -> torch.Tensor:
    env = make_eval_env(task)
    frames = []
    for s in seeds:
        env.set_seed(s)
        frames.append(env.reset()["pixels"])
    env.close()
    return torch.stack(frames)


def methods(
    teacher: str, skip: int, router: str = "none"
) -> dict[str, RoutedVLAPolicy | DenseVLAPolicy]:
    """The policies timed: the dense teacher and each routed mode and baseline at fixed budgets
    (``router``: "none", an untrained router, as the module docstring says; or a router file,
    whose saved routing options then apply except for the budgets set here)."""

    def r(teacher_path, **kwargs):
        if "method" in kwargs and kwargs["method"] != "ac2":
            return RoutedVLAPolicy.from_checkpoint(teacher_path, "none", **kwargs)
        return RoutedVLAPolicy.from_checkpoint(teacher_path, router, **kwargs)

    return {
        "dense teacher": DenseVLAPolicy.from_checkpoint(teacher, seed=0),
        "ac2 dense mode": r(teacher, mode="dense", seed=0),
        "ac2 tokens": r(teacher, mode="tokens", keep_ratio=0.4, seed=0),
        "ac2 layers": r(teacher, mode="layers", num_layers_skipped=skip, seed=0),
        "ac2 cache": r(teacher, mode="cache", tau_cache=0.2, seed=0),
        "ac2 routed": r(
            teacher, mode="routed", keep_ratio=0.4, num_layers_skipped=skip, tau_cache=0.2, seed=0
        ),
        "visual-only routed": r(
            teacher,
            mode="routed",
            method="visual-only",
            keep_ratio=0.4,
            num_layers_skipped=skip,
            tau_cache=0.2,
            seed=0,
        ),
        "fastv-style": r(teacher, method="fastv-style", keep_ratio=0.4, fastv_layer=2, seed=0),
        "visual-similarity-cache": r(teacher, method="visual-similarity-cache", seed=0),
        "static-layer-drop": r(
            teacher, method="static-layer-drop", num_layers_skipped=skip, seed=0
        ),
    }


def run_sequence(policy, frames: list[TensorDictBase]) -> tuple[list[float], list[TensorDictBase]]:
    """One pass over the frames with the policy's own cache state; per-step seconds."""
    cache = None
    if getattr(policy, "needs_cache", False):
        cache = policy.cache_transform()
    times, outs = [], []
    state = None
    for frame in frames:
        td = frame.clone()
        if cache is not None:
            if state is None or int(td["step_count"]) == 0:
                state = cache.forward(td.clone()).select(CACHE)  # an empty cache
            td.update(state)
        t0 = time.perf_counter()
        out = policy(td)
        times.append(time.perf_counter() - t0)
        if cache is not None:
            state = out.get("next").select(CACHE).clone()
        outs.append(out)
    return times, outs


def route_means(outs: list[TensorDictBase]) -> dict[str, float]:
    """Per-step means of the route keys the policy wrote over one pass."""
    return {
        "flops": statistics.fmean(float(o[FLOPS]) for o in outs),
        "hit": statistics.fmean(float(o[CACHE_HIT]) for o in outs),
        "tokens": statistics.fmean(float(o[TOKEN_MASK].sum()) for o in outs),
        "layers": statistics.fmean(float(o[LAYER_MASK].sum()) for o in outs),
    }


def flop_check(policy, frame: TensorDictBase) -> float:
    """The policy's own FLOP count of one step over ``FlopCounterMode``'s count of that call."""
    td = frame.clone()
    if getattr(policy, "needs_cache", False):
        td.update(policy.cache_transform().forward(td.clone()).select(CACHE))
    with FlopCounterMode(display=False) as counter:
        counted = float(policy(td)[FLOPS])
    return counted / int(counter.get_total_flops())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--teacher", default=str(ac2vla_rl.DEFAULT_TEACHER))
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--steps", type=int, default=60, help="recorded closed-loop steps")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds over all methods")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--layers-skipped", type=int, default=2)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument(
        "--router",
        default="none",
        help='"none" (an untrained router at the fixed budgets), "default" or a router file',
    )
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    frames = record(args.teacher, args.task, args.steps, args.seed)
    pols = methods(args.teacher, args.layers_skipped, args.router)
    for pol in pols.values():  # warm-up
        run_sequence(pol, frames[:5])
    times: dict[str, list[float]] = {name: [] for name in pols}
    stats: dict[str, dict] = {}
    for r in range(args.repeats):
        for name, pol in pols.items():
            pol.reset_noise(0)
            t, outs = run_sequence(pol, frames)
            times[name].append(statistics.fmean(t))  # this round's mean step time
            if r == 0:  # every round routes alike (same frames, fresh cache, noise reseeded)
                stats[name] = route_means(outs)
    # counted vs FlopCounterMode on one step (a miss) per method
    for name, pol in pols.items():
        stats[name]["flop_check"] = flop_check(pol, frames[3])

    base_ms = statistics.median(times["dense teacher"]) * 1e3
    base_f = stats["dense teacher"]["flops"]
    print(
        f"{args.task}, {len(frames)} recorded steps x {args.repeats} rounds, "
        f"{args.threads} threads, layers skipped {args.layers_skipped}, keep 0.4, tau_cache 0.2"
    )
    header = (
        f"{'method':26s} {'ms/step':>8s} {'speed-up':>8s} {'MFLOP':>8s} {'FLOPs':>7s} "
        f"{'hits':>6s} {'tokens':>7s} {'layers':>6s} {'count/FCM':>9s}"
    )
    print(header)
    results = {}
    for name in pols:
        ms = statistics.median(times[name]) * 1e3
        s = stats[name]
        results[name] = {"ms_per_step": ms, "speedup": base_ms / ms, **s}
        results[name]["flops_ratio"] = s["flops"] / base_f
        print(
            f"{name:26s} {ms:8.2f} {base_ms / ms:7.2f}x {s['flops'] / 1e6:8.1f} "
            f"{100 * s['flops'] / base_f:6.1f}% {100 * s['hit']:5.0f}% {s['tokens']:7.1f} "
            f"{s['layers']:6.2f} {s['flop_check']:9.3f}"
        )

    # hash rates on real frames
    routed = pols["ac2 routed"].model
    teacher = routed.teacher

    def hash_of(v_bar: torch.Tensor) -> torch.Tensor:  # the routed policy's calibrated hash
        return vision_hash(v_bar, routed.hash_proj, routed.hash_center, routed.hash_scale)

    with torch.no_grad():
        px = torch.stack([f["pixels"] for f in frames])
        v = vision_pool(teacher.encode_vision(px))
        h = hash_of(v)
        g = torch.Generator().manual_seed(0)
        noisy = v + 1e-3 * v.std() * torch.randn(v.shape, generator=g)
        stable = (hash_of(noisy) == h).float().mean()
        consecutive = (h[1:] == h[:-1]).float().mean()
        firsts = episode_firsts(args.task, list(range(args.seed + 100, args.seed + 140)))
        hf = hash_of(vision_pool(teacher.encode_vision(firsts)))
        pairs = ~torch.eye(hf.numel(), dtype=torch.bool)
        differ = (hf[:, None] != hf[None, :])[pairs].float().mean()
        apart = (h[20:] == h[:-20]).float().mean() if h.numel() > 20 else float("nan")
    hash_rates = {
        "stable_under_1e-3_noise": float(stable),
        "consecutive_same": float(consecutive),
        "same_20_steps_apart": float(apart),
        "first_frame_pairs_differ_40_episodes": float(differ),
        "bits": int(routed.hash_proj.shape[1]),
    }
    print("vision hash:", json.dumps(hash_rates))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps({"args": vars(args), "methods": results, "hash": hash_rates}, indent=2)
        )


if __name__ == "__main__":
    main()
