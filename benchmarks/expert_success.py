"""Success rate of the scripted experts: N seeded episodes per task, no images.

By default runs :func:`ac2vla_rl.demos.collect_demos` with ``dry_run=True`` (the same collector
path as ``train/collect.py --dry-run``, whose episode seeds are hashed from ``--seed``) and
prints one line per task, then the summary JSON.

``--seed-start N`` runs episodes ``N, N + 1, ...`` instead, each from ``env.set_seed(N + i)``
(as the evaluation suite seeds its episodes), in this process, and also reports when the expert
first closes its fingers (the ``GRASP`` phase) and, with ``--perturb``, what the disturbance
did: applied or skipped (and why), at which step, and the success of the episodes in which it
was applied. ``--perturb`` (both modes) runs the perturbed suite
(:mod:`ac2vla_rl.envs.perturbation`).

Examples::

    python benchmarks/expert_success.py --episodes 50             # collection noise (0.5)
    python benchmarks/expert_success.py --episodes 50 --noise 0   # the deterministic expert
    # the perturbed suite, evaluation seeds 10000-10049, standard suite alongside
    python benchmarks/expert_success.py --seed-start 10000 --perturb default --compare
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import numpy as np
import torch

from ac2vla_rl.demos import collect_demos
from ac2vla_rl.envs.perturbation import PERTURB_HELP, resolve_perturbation
from ac2vla_rl.envs.tasks import get_task, task_names

__all__ = ["main", "run_seeded"]


def run_seeded(
    task: str, episodes: int, seed_start: int, noise: float, perturb: str | None
) -> dict[str, Any]:
    """``episodes`` expert episodes of ``task`` seeded ``seed_start + i``: success, lengths,
    first-GRASP steps and (with ``perturb``) the disturbances."""
    from ac2vla_rl.envs.experts import PHASE_KEY, Phase, ScriptedExpert, make_expert_env

    env = make_expert_env(task, seed=0, pixels=False, perturb=perturb)
    expert = ScriptedExpert(task, noise=noise, seed=0)
    base = env.base_env
    rows = []
    start = time.perf_counter()
    try:
        for i in range(episodes):
            seed = seed_start + i
            env.set_seed(seed)
            td = env.rollout(base.horizon, expert, break_when_any_done=True)
            phases = td[PHASE_KEY].reshape(-1).numpy()
            grasp = np.nonzero(phases == int(Phase.GRASP))[0]
            event = base.last_perturbation
            rows.append(
                {
                    "seed": seed,
                    "success": bool(td["next", "success"].any()),
                    "length": int(td.shape[0]),
                    "first_grasp": int(grasp[0]) if len(grasp) else None,
                    "perturbation": None if event is None else event.as_dict(),
                }
            )
    finally:
        env.close()
    wall = time.perf_counter() - start
    ok = sum(r["success"] for r in rows)
    grasps = [r["first_grasp"] for r in rows if r["first_grasp"] is not None]
    out: dict[str, Any] = {
        "episodes": episodes,
        "successes": ok,
        "success_rate": ok / episodes,
        "mean_length": statistics.fmean(r["length"] for r in rows),
        "first_grasp": _spread(grasps),
        "wall_s": wall,
        "failed_seeds": [r["seed"] for r in rows if not r["success"]],
    }
    events = [r for r in rows if r["perturbation"] is not None]
    if events:
        applied = [r for r in events if r["perturbation"]["status"] == "applied"]
        reasons: dict[str, int] = {}
        for r in events:
            if r["perturbation"]["status"] != "applied":
                key = r["perturbation"]["reason"] or r["perturbation"]["status"]
                reasons[key] = reasons.get(key, 0) + 1
        kinds: dict[str, int] = {}
        for r in applied:
            kinds[r["perturbation"]["kind"]] = kinds.get(r["perturbation"]["kind"], 0) + 1
        out["perturbation"] = {
            "applied": len(applied),
            "kinds": kinds,
            "not_applied": reasons,
            "steps": _spread([r["perturbation"]["step"] for r in applied]),
            "applied_successes": sum(r["success"] for r in applied),
        }
    out["rows"] = rows
    return out


def _pair_with_standard(perturbed: dict[str, Any], standard: dict[str, Any]) -> None:
    """How many disturbances came before the first GRASP of the same seed's standard episode
    (the undisturbed expert's grasp time), and how many before it was solved."""
    grasp = {r["seed"]: r["first_grasp"] for r in standard["rows"]}
    solved = {r["seed"]: r["length"] if r["success"] else None for r in standard["rows"]}
    applied = [r for r in perturbed["rows"] if (r["perturbation"] or {}).get("status") == "applied"]
    p = perturbed["perturbation"]
    p["before_standard_grasp"] = sum(
        grasp[r["seed"]] is None or r["perturbation"]["step"] < grasp[r["seed"]] for r in applied
    )
    p["before_standard_solved"] = sum(
        solved[r["seed"]] is None or r["perturbation"]["step"] < solved[r["seed"]] - 1
        for r in applied
    )


def _spread(values: list[int]) -> dict[str, float] | None:
    if not values:
        return None
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def _print_seeded(task: str, label: str, res: dict[str, Any]) -> None:
    g = res["first_grasp"]
    grasp = "" if g is None else f"   first GRASP step {g['min']}/{g['median']:g}/{g['max']}"
    print(
        f"  {task:<13} {label:<10} {res['successes']:>3}/{res['episodes']:<3} = "
        f"{res['success_rate']:.0%}   mean length {res['mean_length']:.0f}{grasp}"
        f"   ({res['wall_s']:.0f} s)"
    )
    p = res.get("perturbation")
    if p is not None:
        s = p["steps"]
        steps = "" if s is None else f" at steps {s['min']}/{s['median']:g}/{s['max']}"
        print(
            f"  {'':<13} {'':<10} displaced in {p['applied']}{steps} {p['kinds']}, "
            f"{p['applied_successes']} of them solved; not applied: {p['not_applied'] or 'none'}"
        )
        if "before_standard_grasp" in p:
            print(
                f"  {'':<13} {'':<10} {p['before_standard_grasp']} of them before the standard "
                f"episode's first GRASP, {p['before_standard_solved']} before its success"
            )
    if res["failed_seeds"]:
        print(f"  {'':<13} {'':<10} failed seeds: {res['failed_seeds']}")


def main(argv: list[str] | None = None) -> dict:
    """Measure and print the experts' success per task; return the summary."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=task_names(), help="tasks to run")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task")
    parser.add_argument("--noise", type=float, default=0.5, help="expert noise scale")
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    parser.add_argument(
        "--seed-start",
        type=int,
        default=None,
        help="seed episodes N, N+1, ... directly (env.set_seed, as evaluations do; e.g. 10000)",
    )
    parser.add_argument("--perturb", default="none", help=PERTURB_HELP)
    parser.add_argument(
        "--compare",
        action="store_true",
        help="with --seed-start and --perturb: also run the standard suite on the same seeds",
    )
    parser.add_argument("--workers", type=int, default=1, help="env processes")
    parser.add_argument("--json", default=None, help="also write the summary to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    tasks = [get_task(t).name for t in args.tasks]
    for t in tasks:
        resolve_perturbation(t, args.perturb)  # fail early on a bad --perturb
    perturb = None if args.perturb.strip().lower() == "none" else args.perturb
    if args.seed_start is not None:
        summary: dict[str, Any] = {"noise": args.noise, "seed_start": args.seed_start}
        summary["perturb"] = args.perturb
        summary["tasks"] = {}
        print(
            f"expert success, {args.episodes} episodes per task (seeds {args.seed_start}-"
            f"{args.seed_start + args.episodes - 1}), noise {args.noise}, perturb {args.perturb}:"
        )
        for task in tasks:
            entry = {}
            if args.compare and perturb is not None:
                entry["standard"] = run_seeded(
                    task, args.episodes, args.seed_start, args.noise, None
                )
                _print_seeded(task, "standard", entry["standard"])
            entry["perturbed" if perturb is not None else "standard"] = res = run_seeded(
                task, args.episodes, args.seed_start, args.noise, perturb
            )
            if perturb is not None:
                spec = resolve_perturbation(task, perturb)
                entry["perturbation_spec"] = spec.spec_string()
                if "standard" in entry:
                    _pair_with_standard(res, entry["standard"])
            _print_seeded(task, "perturbed" if perturb is not None else "standard", res)
            summary["tasks"][task] = entry
        brief = {
            t: {k: {"success_rate": v["success_rate"]} for k, v in e.items() if isinstance(v, dict)}
            for t, e in summary["tasks"].items()
        }
        print(json.dumps(brief, indent=1))
    else:
        summary = collect_demos(
            None,
            tasks=tasks,
            episodes_per_task=args.episodes,
            workers=args.workers,
            seed=args.seed,
            noise=args.noise,
            dry_run=True,
            progress=False,
            env_kwargs=None if perturb is None else {"perturb": perturb},
        )
        print(
            f"expert success, {args.episodes} episodes per task, noise {args.noise}, "
            f"perturb {args.perturb}:"
        )
        for task, c in summary["tasks"].items():
            ok = c["attempts"] - c["failures"]
            mean_len = c["frames"] / max(c["attempts"], 1)
            print(
                f"  {task:<13} {ok:>3}/{c['attempts']:<3} = {c['success_rate']:.0%}"
                f"   mean length {mean_len:.0f} steps"
            )
        print(f"  ({summary['env_frames']} env steps in {summary['wall_time_s']:.0f} s)")
        print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
