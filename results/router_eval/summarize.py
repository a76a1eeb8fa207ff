"""Summarise results/router_eval's JSONs (written by run.sh): summary.json and the Markdown table
of checkpoints/ROUTER.md and the README (printed).

Per task and pooled over tasks (success over all episodes; per-step stats weighted by steps):
success with its Wilson 95% interval, the paired difference in points (same seeds), the FLOPs
share (mean routed FLOPs per step over mean dense FLOPs per step), cache hits, tokens kept and
layers run per step, the mean policy step in ms and the speed-up (ratio of mean steps).

Usage: python results/router_eval/summarize.py [DIR] [--suffix SUFFIX]

DIR defaults to this folder; ``--suffix _ensemble`` reads ``{task}_sighted_ensemble.json`` and
``{task}_sighted_ensemble_ac2_routed.json`` (the runs of ``results/router_eval_ensemble/run.sh``).
``summary.json`` is written into DIR.
"""

import argparse
import json
from pathlib import Path

from ac2vla_rl.eval import wilson_interval

HERE = Path(__file__).parent
TASKS = ("Lift", "Stack", "PickPlaceCan", "Door")
STATS = ("flops_per_step", "latency_ms", "cache_hit_rate", "tokens_kept", "layers_run")


def pool(runs):
    k = sum(r["successes"] for r in runs)
    n = sum(r["episodes"] for r in runs)
    steps = [sum(r["lengths"]) for r in runs]
    out = {
        "successes": k,
        "episodes": n,
        "success_rate": k / n,
        "ci95": list(wilson_interval(k, n)),
    }
    for s in STATS:
        out[s] = sum(r.get(s, 0.0) * w for r, w in zip(runs, steps, strict=True)) / sum(steps)
    out["mean_length"] = sum(steps) / n
    out["episode_success"] = [e for r in runs for e in r["episode_success"]]
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", nargs="?", default=str(HERE))
    parser.add_argument("--suffix", default="")
    args = parser.parse_args()
    here, sfx = Path(args.dir), args.suffix
    rows, summary = {}, {"tasks": {}}
    for task in TASKS:
        dense = json.loads((here / f"{task}_sighted{sfx}.json").read_text())
        routed = json.loads((here / f"{task}_sighted{sfx}_ac2_routed.json").read_text())
        rows[task] = (dense, routed)
    rows["all"] = (pool([d for d, _ in rows.values()]), pool([r for _, r in rows.values()]))
    lines = [
        "| task | dense teacher | routed (shipped router) | paired diff. (points) | FLOPs share "
        "| cache hits | tokens kept | layers run | ms/step dense / routed | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, (d, r) in rows.items():
        assert d["episode_success"] is not None and len(d["episode_success"]) == len(
            r["episode_success"]
        ), "dense and routed must run the same episodes"
        diff = 100 * (r["success_rate"] - d["success_rate"])
        share = r["flops_per_step"] / d["flops_per_step"]
        speed = d["latency_ms"] / r["latency_ms"]
        summary["tasks"][task] = {
            "dense": {k: d[k] for k in ("successes", "episodes", "success_rate", "ci95", *STATS)},
            "routed": {k: r[k] for k in ("successes", "episodes", "success_rate", "ci95", *STATS)},
            "paired_difference": diff / 100,
            "flops_share": share,
            "speedup": speed,
        }

        def cell(x):
            lo, hi = x["ci95"]
            return (
                f"{x['successes']}/{x['episodes']} = {100 * x['success_rate']:.0f}% "
                f"({100 * lo:.0f}-{100 * hi:.0f}%)"
            )

        lines.append(
            f"| {task} | {cell(d)} | {cell(r)} | {diff:+.0f} | {100 * share:.1f}% | "
            f"{100 * r['cache_hit_rate']:.0f}% | {r['tokens_kept']:.1f} | {r['layers_run']:.2f} | "
            f"{d['latency_ms']:.2f} / {r['latency_ms']:.2f} | {speed:.2f}x |"
        )
    (here / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
