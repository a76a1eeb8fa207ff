"""Dense against routed per-step latency and FLOPs, eager and compiled, side by side in one run.

Two measurements, both printed as ratios of mean step times (cache-hit steps are short, so a
median would hide them whenever fewer than half the steps hit), with p90 beside them:

1. **Recorded sequence** (no simulator in the loop): a closed-loop dense episode of ``--task`` is
   recorded once (``benchmarks/routed_cost.py``'s sequence: seed 10000, with its action
   context), then every policy replays it with its own cache state. The policies (dense eager,
   routed eager, dense compiled, routed compiled) are timed round-robin, ``--repeats`` rounds,
   so machine noise falls on all alike. A policy's time is the median over rounds of its
   round's mean step time; p90 is over every timed step.
2. **Closed loop** (``--closed-loop N``): the routed policy drives the env for ``N`` steps; at
   every step the dense policy is timed on the same observation, and the order of the two
   alternates per step. Eager and compiled pairs run one after the other. An untimed closed-loop
   pass on seed + 1 comes first (``--closed-loop-warmup``, 200 steps), and a timed step at which
   either policy still built a compiled graph is left out of both means and reported apart: one
   compile of a new routed graph (0.4-0.8 s) inside 190 timed steps would add 2-4 ms to the
   routed mean, more than the step itself saves.
Routed means the fixed budgets of the issue: an untrained router (``--router none``) forced to
keep ratio 0.4, ``--layers-skipped`` (2) of 6 layers skipped and tau_cache 0.2 (an untrained
router's p_cache is 0.5, so it requests reuse at every step). ``--router default`` times the
shipped router with its saved options instead. ``--hit-chunk stored --cache-max-age 3`` times
the shipped router's way of serving a hit (the chunk stored with the cached feature, advanced;
no head run) at the same budgets. Also printed: the per-stage cost of the routed
step, eager and compiled (:data:`ac2vla_rl.models.stage_timer.ROUTED_STAGES`, plus the policy's
tensordict I/O), whether compiled actions equal eager ones, and the compile warm-up.

    python benchmarks/policy_speed.py                       # CPU, 2 threads
    python benchmarks/policy_speed.py --closed-loop 200 --json results/speed/policy_speed.json
    python benchmarks/policy_speed.py --device cuda         # on a GPU (synchronised timing)
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase

sys.path.insert(0, str(Path(__file__).resolve().parent))

from routed_cost import KEEP, record  # noqa: E402

import ac2vla_rl  # noqa: E402
from ac2vla_rl.keys import ACTION_CHUNK, CACHE, CACHE_HIT, FLOPS  # noqa: E402
from ac2vla_rl.models.stage_timer import ROUTED_STAGES, StageTimer  # noqa: E402
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy  # noqa: E402


def make_policies(args, compile: bool) -> dict[str, DenseVLAPolicy | RoutedVLAPolicy]:
    kw = {"seed": 0, "device": args.device, "compile": compile}
    dense = DenseVLAPolicy.from_checkpoint(args.teacher, **kw)
    budgets = {}
    if args.router == "none":
        budgets = {
            "mode": "routed",
            "keep_ratio": 0.4,
            "num_layers_skipped": args.layers_skipped,
            "tau_cache": 0.2,
        }
    if args.hit_chunk is not None:
        budgets["hit_chunk"] = args.hit_chunk
    if args.cache_max_age is not None:
        budgets["cache_max_age"] = args.cache_max_age
    torch.manual_seed(0)  # the same untrained router for the eager and the compiled policy
    routed = RoutedVLAPolicy.from_checkpoint(args.teacher, args.router, **budgets, **kw)
    tag = "compiled" if compile else "eager"
    return {f"dense {tag}": dense, f"routed {tag}": routed}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def run_sequence(
    policy, frames: list[TensorDictBase], device: str
) -> tuple[list[float], list[TensorDictBase]]:
    """One pass over the frames with the policy's own cache state: per-step seconds, outputs."""
    cache = policy.cache_transform() if getattr(policy, "needs_cache", False) else None
    times, outs, state = [], [], None
    for frame in frames:
        td = frame.clone()
        if cache is not None:
            if state is None or int(td["step_count"]) == 0:
                state = cache.forward(td.clone()).select(CACHE)
            td.update(state)
        sync(device)
        t0 = time.perf_counter()
        out = policy(td)
        sync(device)
        times.append(time.perf_counter() - t0)
        if cache is not None:
            state = out.get("next").select(CACHE).clone()
        outs.append(out)
    return times, outs


def p90(values: list[float]) -> float:
    return statistics.quantiles(values, n=10)[-1] if len(values) > 1 else values[0]


def stage_table(policy, frames, device: str, passes: int) -> dict[str, float]:
    """Mean ms per step of each stage of the routed step, and the policy's own I/O."""
    timer = StageTimer(sync=(lambda: sync(device)) if device.startswith("cuda") else None)
    policy.model.timer = timer
    total = 0.0
    try:
        for _ in range(passes):
            policy.reset_noise(0)
            t, _ = run_sequence(policy, frames, device)
            total += sum(t)
    finally:
        policy.model.timer = None
    out = {name: timer.mean_ms().get(name, 0.0) for name in ROUTED_STAGES}
    step_ms = 1e3 * total / max(timer.steps, 1)
    out["tensordict I/O"] = step_ms - sum(out.values())
    out["step"] = step_ms
    return out


def _graphs(policy) -> int:
    """Compiled graphs the policy's network has built so far (0 when eager)."""
    compiled = policy.vla.compiled
    return 0 if compiled is None else compiled.num_graphs


def closed_loop(args, dense, routed, seed: int, steps: int) -> dict[str, float]:
    """The routed policy drives the env for ``steps`` steps from ``seed``; the dense one is timed
    on the same observations, the order alternating per step.

    A step at which either policy built a new compiled graph is left out of both policies' means
    (its compile is warm-up, not a step's cost): how many there were, and their time, are
    reported beside the means. :func:`main` runs one untimed closed-loop pass on another seed
    first, so in the timed pass only states that pass did not visit can still build a graph.
    """
    from ac2vla_rl.eval import make_eval_env

    env = make_eval_env(args.task)
    env.append_transform(routed.cache_transform())
    env.set_seed(seed)
    td = env.reset()
    dense_t, routed_t, hits, flops_d, flops_r = [], [], [], [], []
    compiling, compile_s = 0, 0.0
    for step in range(steps):
        obs = td.select(*KEEP, CACHE).clone()
        pair = [("d", dense), ("r", routed)]
        if step % 2:
            pair.reverse()
        built, dts = False, {}
        for name, pol in pair:
            x = obs.clone()
            graphs = _graphs(pol)
            sync(args.device)
            t0 = time.perf_counter()
            out = pol(x)
            sync(args.device)
            dts[name] = time.perf_counter() - t0
            built |= _graphs(pol) != graphs
            if name == "d":
                flops_d.append(float(out[FLOPS]))
            else:
                hits.append(float(out[CACHE_HIT]))
                flops_r.append(float(out[FLOPS]))
                act = out
        if built:
            compiling += 1
            compile_s += dts["d"] + dts["r"]
        else:
            dense_t.append(dts["d"])
            routed_t.append(dts["r"])
        td.update(act.select("action", ("next", CACHE)))
        td = env.step(td)
        nxt = td.get("next").clone()
        if bool(nxt["done"].any()):
            nxt = env.reset()
        td = nxt
    env.close()
    d_ms = statistics.fmean(dense_t) * 1e3
    r_ms = statistics.fmean(routed_t) * 1e3
    return {
        "steps": len(dense_t),
        "compile_steps": compiling,
        "compile_steps_s": compile_s,
        "dense_ms": d_ms,
        "routed_ms": r_ms,
        "dense_p90_ms": p90(dense_t) * 1e3,
        "routed_p90_ms": p90(routed_t) * 1e3,
        "speedup": d_ms / r_ms,
        "flops_share": statistics.fmean(flops_r) / statistics.fmean(flops_d),
        "cache_hit_rate": statistics.fmean(hits),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--teacher", default=str(ac2vla_rl.DEFAULT_TEACHER))
    parser.add_argument("--router", default="none", help='"none" (fixed budgets), "default"')
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--steps", type=int, default=60, help="recorded closed-loop steps")
    parser.add_argument("--repeats", type=int, default=7, help="timed rounds over all policies")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--layers-skipped", type=int, default=2)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-eager", action="store_true", help="time the compiled path only")
    parser.add_argument(
        "--closed-loop", type=int, default=0, metavar="N", help="also N closed-loop steps"
    )
    parser.add_argument(
        "--closed-loop-warmup",
        type=int,
        default=200,
        metavar="N",
        help="untimed closed-loop steps on seed + 1 before the timed ones (0: none)",
    )
    parser.add_argument(
        "--hit-chunk",
        default=None,
        choices=("decode", "shift", "stored"),
        help="a cache hit's chunk (RoutingConfig.hit_chunk; default: the router's, decode "
        "for --router none); shift and stored need --cache-max-age",
    )
    parser.add_argument(
        "--cache-max-age", type=int, default=None, help="RoutingConfig.cache_max_age"
    )
    parser.add_argument("--stage-passes", type=int, default=3, help="passes for the stage table")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device here")

    frames = record(args.teacher, args.task, args.steps, args.seed)
    frames = [f.to(args.device) for f in frames]
    pols: dict[str, DenseVLAPolicy | RoutedVLAPolicy] = {}
    if not args.no_eager:
        pols.update(make_policies(args, compile=False))
    compiled = make_policies(args, compile=True)
    warmup = {}
    for name, pol in compiled.items():  # the first pass builds every graph the sequence needs
        t0 = time.perf_counter()
        run_sequence(pol, frames, args.device)
        warmup[name] = {
            "first_pass_s": time.perf_counter() - t0,
            "graphs": pol.vla.compiled.num_graphs,
        }
    pols.update(compiled)
    for pol in pols.values():
        run_sequence(pol, frames[:5], args.device)

    times: dict[str, list[float]] = {n: [] for n in pols}
    steps: dict[str, list[float]] = {n: [] for n in pols}
    stats: dict[str, dict[str, float]] = {}
    chunks: dict[str, torch.Tensor] = {}
    for r in range(args.repeats):
        for name, pol in pols.items():
            pol.reset_noise(0)
            t, outs = run_sequence(pol, frames, args.device)
            times[name].append(statistics.fmean(t))
            steps[name] += t
            if r == 0:
                stats[name] = {
                    "flops": statistics.fmean(float(o[FLOPS]) for o in outs),
                    "cache_hit_rate": statistics.fmean(float(o[CACHE_HIT]) for o in outs),
                }
                chunks[name] = torch.stack([o[ACTION_CHUNK] for o in outs]).cpu()
    for name in compiled:  # the warm-up minus one warm pass
        warm_pass = statistics.median(times[name]) * len(frames)
        warmup[name]["warmup_s"] = warmup[name]["first_pass_s"] - warm_pass

    results: dict[str, dict] = {}
    for name in pols:
        results[name] = {
            "mean_ms": statistics.median(times[name]) * 1e3,
            "p90_ms": p90(steps[name]) * 1e3,
            **stats[name],
        }
    print(
        f"{args.task}, {len(frames)} recorded steps x {args.repeats} rounds, device "
        f"{args.device}, {args.threads} threads, router {args.router!r}"
        + (
            f" at keep 0.4, {args.layers_skipped} layers skipped, tau_cache 0.2"
            if args.router == "none"
            else ""
        )
        + (f", hit_chunk {args.hit_chunk}" if args.hit_chunk else "")
        + (f", cache_max_age {args.cache_max_age}" if args.cache_max_age else "")
    )
    print(f"{'policy':18s} {'mean ms':>8s} {'p90 ms':>8s} {'MFLOP':>8s} {'hits':>6s}")
    for name, r in results.items():
        print(
            f"{name:18s} {r['mean_ms']:8.2f} {r['p90_ms']:8.2f} {r['flops'] / 1e6:8.1f} "
            f"{100 * r['cache_hit_rate']:5.0f}%"
        )
    ratios = {}
    for tag in ("eager", "compiled"):
        if f"dense {tag}" in results:
            d, r = results[f"dense {tag}"], results[f"routed {tag}"]
            share = r["flops"] / d["flops"]
            ratios[tag] = {
                "speedup": d["mean_ms"] / r["mean_ms"],
                "flops_share": share,
                "limit": 1 / share,
                "speedup_x_share": d["mean_ms"] / r["mean_ms"] * share,
            }
    if "eager" in ratios:
        for kind in ("dense", "routed"):
            e, c = results[f"{kind} eager"], results[f"{kind} compiled"]
            ratios[f"{kind} compiled over eager"] = e["mean_ms"] / c["mean_ms"]
            ratios[f"{kind} max |compiled - eager| action"] = float(
                (chunks[f"{kind} eager"] - chunks[f"{kind} compiled"]).abs().max()
            )
    for key, value in ratios.items():
        if isinstance(value, dict):
            print(
                f"routed/dense {key}: speed-up {value['speedup']:.2f}x at a FLOPs share of "
                f"{100 * value['flops_share']:.1f}% (limit {value['limit']:.2f}x; speed-up x "
                f"share {value['speedup_x_share']:.2f})"
            )
        else:
            print(f"{key}: {value:.3g}")
    for name, w in warmup.items():
        print(
            f"warm-up {name}: {w['warmup_s']:.1f} s over a warm pass ({w['graphs']} graphs "
            f"for this sequence)"
        )

    stages = {}
    routed_names = [n for n in pols if n.startswith("routed")]
    for name in routed_names:
        stages[name] = stage_table(pols[name], frames, args.device, args.stage_passes)
    print("per-stage cost of the routed step, ms per step (mean over the sequence):")
    print(f"{'stage':16s}" + "".join(f"{n:>18s}" for n in routed_names))
    for stage in (*ROUTED_STAGES, "tensordict I/O", "step"):
        print(f"{stage:16s}" + "".join(f"{stages[n][stage]:18.3f}" for n in routed_names))

    loop = {}
    if args.closed_loop:
        for tag in ("eager", "compiled"):
            if f"dense {tag}" not in pols:
                continue
            d, r = pols[f"dense {tag}"], pols[f"routed {tag}"]
            warm = args.closed_loop_warmup
            if warm:  # untimed, on another seed: builds the graphs closed-loop states need
                w = closed_loop(args, d, r, args.seed + 1, warm)
                print(
                    f"closed-loop warm-up {tag} (seed {args.seed + 1}, {warm} steps): "
                    f"{w['compile_steps']} steps built graphs ({w['compile_steps_s']:.1f} s)"
                )
            loop[tag] = c = closed_loop(args, d, r, args.seed, args.closed_loop)
            print(
                f"closed loop {tag}, {c['steps']} steps: dense {c['dense_ms']:.2f} ms, routed "
                f"{c['routed_ms']:.2f} ms (p90 {c['dense_p90_ms']:.2f} / {c['routed_p90_ms']:.2f})"
                f": {c['speedup']:.2f}x at a FLOPs share of {100 * c['flops_share']:.1f}%, "
                f"{100 * c['cache_hit_rate']:.0f}% hits; {c['compile_steps']} steps built a "
                f"graph ({c['compile_steps_s']:.2f} s, left out of both means)"
            )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "args": vars(args),
            "machine": {
                "platform": platform.platform(),
                "processor": platform.processor(),
                "torch": torch.__version__,
                "device": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu",
            },
            "policies": results,
            "ratios": ratios,
            "warmup": warmup,
            "stages_ms": stages,
            "closed_loop": loop,
        }
        Path(args.json).write_text(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
