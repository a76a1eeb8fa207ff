"""Calibrate the perturbed suite's disturbance on the selection seeds: expert, dense, chunk-stride-8.

For each task, a small grid of disturbance windows and distances (the window placed relative to
when the scripted expert first closes its fingers on the *undisturbed* selection episodes,
median step ``g``: early ``[0.25 g, 0.6 g]`` and late ``[0.6 g, 0.95 g]``; distances 4-6 cm
and 6-8 cm), and for each candidate the success of the scripted expert, of the dense teacher
and of ``chunk-stride-8`` on the same selection episodes (seeds 40000 + i, never the reported
10000 + i). The rule (issue 30): among the candidates where the expert keeps >= 90%, the one
where dense minus chunk-stride-8 is largest (ties: the later window, then the larger distance).

The policies' episodes are stored in blocks under ``--store`` (the tables suite's
:func:`~ac2vla_rl.eval.suite.run_settings`: a rerun resumes); the summary goes to ``--json``.

    python benchmarks/perturb_calibration.py                       # 4 tasks, 10 episodes each
    python benchmarks/perturb_calibration.py --tasks Lift --episodes 20
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from expert_success import run_seeded  # noqa: E402

import ac2vla_rl  # noqa: E402
from ac2vla_rl.eval.suite import (  # noqa: E402
    Setting,
    chunk_stride_setting,
    paired_difference,
    run_settings,
)
from ac2vla_rl.eval.suite.runner import _atomic_json, _slug  # noqa: E402

__all__ = ["calibration_markdown", "candidates", "choose", "main"]


def candidates(first_grasp: float) -> list[str]:
    """The grid's disturbance specs (``steps=A-B,cm=LO-HI``) for an expert that first grasps at
    step ``first_grasp`` (median)."""
    g = max(float(first_grasp), 8.0)
    windows = [
        (max(1, math.floor(0.25 * g)), max(2, math.floor(0.6 * g))),
        (max(2, math.floor(0.6 * g)), max(3, math.floor(0.95 * g))),
    ]
    return [f"steps={a}-{b},cm={lo}-{hi}" for a, b in windows for lo, hi in ((4, 6), (6, 8))]


def choose(rows: list[dict], min_expert: float = 0.9) -> str | None:
    """The spec the rule picks among ``rows`` (``{"spec", "expert", "dense", "chunk_stride_8"}``
    success rates, in grid order: a later row is a later window or a larger distance)."""
    ok = [(i, r) for i, r in enumerate(rows) if r["expert"] >= min_expert]
    if not ok:
        return None
    return max(ok, key=lambda ir: (ir[1]["dense"] - ir[1]["chunk_stride_8"], ir[0]))[1]["spec"]


def calibration_markdown(out: dict) -> str:
    """The calibration as a Markdown table (written beside the JSON)."""
    first, last = out["seeds"]
    lines = [
        f"Selection seeds {first}-{last}, expert noise {out['expert_noise']:g}. Rule: "
        f"{out['rule']}.",
        "",
        "| task | disturbance | expert | dense | chunk-stride-8 | dense - cs8, points (95% CI) "
        "| chosen |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, t in out["tasks"].items():
        for r in t["candidates"]:
            d = r["dense_minus_cs8"]
            lo, hi = d["ci95"]
            lines.append(
                f"| {task} | `{r['spec']}` | {r['expert']:.0%} | {r['dense']:.0%} | "
                f"{r['chunk_stride_8']:.0%} | {100 * d['diff']:+.0f} ({100 * lo:+.0f} to "
                f"{100 * hi:+.0f}) | {'yes' if r['spec'] == t['chosen'] else ''} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["Lift", "Stack", "PickPlaceCan", "Door"])
    p.add_argument("--episodes", type=int, default=10, help="selection episodes per candidate")
    p.add_argument("--seed", type=int, default=40_000, help="selection seeds start here")
    p.add_argument("--expert-noise", type=float, default=0.0, help="the expert's action noise")
    p.add_argument("--teacher", default=str(ac2vla_rl.DEFAULT_TEACHER))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--store", default="runs/perturb_calibration", help="episode blocks (resumable)")
    p.add_argument("--json", default="results/perturbation/calibration.json")
    args = p.parse_args(argv)
    start = time.perf_counter()
    dense, cs8 = Setting("dense", dense=True), chunk_stride_setting(8)
    out: dict = {
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "expert_noise": args.expert_noise,
        "rule": "expert >= 90%, then the largest dense minus chunk-stride-8 (ties: later, farther)",
        "tasks": {},
    }
    for task in args.tasks:
        base = run_seeded(task, args.episodes, args.seed, args.expert_noise, None)
        g = (base["first_grasp"] or {}).get("median", 20)
        rows = []
        for spec in candidates(g):
            expert = run_seeded(task, args.episodes, args.seed, args.expert_noise, spec)
            runs = run_settings(
                [dense, cs8],
                [task],
                args.episodes,
                args.seed,
                teacher=args.teacher,
                out=Path(args.store) / _slug(spec),
                block=args.episodes,
                workers=args.workers,
                env_kwargs={"perturb": spec},
            )
            d, c = runs["dense"][task]["success"], runs[cs8.name][task]["success"]
            row = {
                "spec": spec,
                "expert": expert["success_rate"],
                "expert_applied": (expert.get("perturbation") or {}).get("applied"),
                "dense": statistics.fmean(d),
                "chunk_stride_8": statistics.fmean(c),
                "dense_minus_cs8": paired_difference(d, c),
            }
            rows.append(row)
            print(
                f"{task:<13} {spec:<24} expert {row['expert']:.0%} "
                f"(applied {row['expert_applied']}/{args.episodes})  dense {row['dense']:.0%}  "
                f"chunk-stride-8 {row['chunk_stride_8']:.0%}",
                flush=True,
            )
        out["tasks"][task] = {
            "expert_undisturbed": base["success_rate"],
            "first_grasp": base["first_grasp"],
            "candidates": rows,
            "chosen": choose(rows),
        }
        print(f"{task}: chosen {out['tasks'][task]['chosen']}", flush=True)
        out["wall_s"] = time.perf_counter() - start
        _atomic_json(out, Path(args.json))
        md = Path(args.json).with_suffix(".md")
        md.with_name(f".{md.name}.tmp").write_text(calibration_markdown(out))
        md.with_name(f".{md.name}.tmp").replace(md)
    print(json.dumps({t: v["chosen"] for t, v in out["tasks"].items()}))
    return out


if __name__ == "__main__":
    main()
