"""Recipe: after the object moves, does a teacher's action follow the image or the proprio?

The suite-wide form of ``perturbed_trace.py --swaps``. The deterministic scripted expert
plays each seed of the perturbed suite (so every teacher is asked about the same states); at
``--offsets`` steps after the disturbance (NEW) each teacher's mean first action (``--draws``
noise draws) is computed on NEW's observation, on it with the image of the step just before
the move (OLD) and on it with OLD's ``proprio``. A teacher that sees the move changes its
action when the old image is put back; one that acts on where the arm is changes it when the
old proprio is. Per teacher it reports the mean norm of those two changes (xyz of the action)
and, as a scale, the mean norm of the change the expert made between OLD and NEW. Run from
the repository root (about 10 s per Lift episode and teacher on one core)::

    python experiments/input_reliance.py --task Lift --seeds 40000 40001 40002 \\
        --teachers shipped=ac2vla_rl/checkpoints/dense_teacher.pt \\
        --out results/input_reliance/Lift.json

The episodes are the perturbed suite's, seeded as the evaluations seed them; a seed whose
disturbance is skipped (or comes too late for an offset) is left out and counted.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from perturbed_trace import mean_action, swapped_observations  # noqa: E402
from teacher_tolerance import parse_teachers  # noqa: E402

from ac2vla_rl.cli import parse_options, run_cli  # noqa: E402
from ac2vla_rl.envs.experts import ScriptedExpert  # noqa: E402
from ac2vla_rl.eval.success import make_eval_env  # noqa: E402
from ac2vla_rl.policy import DenseVLAPolicy  # noqa: E402


@dataclass
class RelianceOptions:
    """Options of ``experiments/input_reliance.py``."""

    teachers: list[str] = field(
        default_factory=lambda: ["shipped=ac2vla_rl/checkpoints/dense_teacher.pt"],
        metadata={"help": "name=checkpoint pairs"},
    )
    task: str = field(default="Lift", metadata={"help": "task name"})
    seeds: list[int] = field(
        default_factory=lambda: list(range(40000, 40010)),
        metadata={"help": "episode seeds (selection seeds)"},
    )
    offsets: list[int] = field(
        default_factory=lambda: [3, 7],
        metadata={
            "help": "steps after the move that are asked (1: the first observation that shows "
            "it; the move happens before the action of its step)"
        },
    )
    draws: int = field(default=4, metadata={"help": "noise draws per mean action"})
    max_steps: int = field(default=150, metadata={"help": "episode step limit"})
    out: str = field(default="", metadata={"help": "JSON file of the result (none: print)"})


def expert_episode(task: str, seed: int, max_steps: int, image_size: int = 84):
    """The deterministic expert's perturbed episode of ``seed`` and its disturbance event."""
    env = make_eval_env(task, perturb="default", max_steps=max_steps, image_size=image_size)
    try:
        env.set_seed(seed)
        with torch.no_grad():
            td = env.rollout(max_steps, ScriptedExpert(task), break_when_any_done=True)
        return td, env.base_env.last_perturbation
    finally:
        env.close()


def swap_changes(policy: DenseVLAPolicy, td, new: int, old: int, draws: int) -> dict:
    """The norms (xyz) of the action change at ``new`` when ``old``'s image or proprio is put in."""
    own, with_image, with_proprio = (
        mean_action(policy, x, draws)[:3] for x in swapped_observations(td, new, old)
    )
    return {
        "image": float(np.linalg.norm(with_image - own)),
        "proprio": float(np.linalg.norm(with_proprio - own)),
    }


def main(opts: RelianceOptions) -> dict:
    """Run the episodes, ask every teacher, return (and write to ``opts.out``) the summary."""
    if min(opts.offsets, default=1) < 1 or opts.draws < 1:
        raise ValueError(
            f"--offsets takes steps >= 1 after the move and --draws >= 1, got {opts.offsets} "
            f"and {opts.draws}"
        )
    torch.set_num_threads(1)
    teachers = parse_teachers(opts.teachers)
    policies = {name: DenseVLAPolicy.from_checkpoint(path) for name, path in teachers.items()}
    sizes = {p.model.config.image_size for p in policies.values()}
    if len(sizes) != 1:
        raise ValueError(f"the teachers see different image sizes {sorted(sizes)}; ask them apart")
    image_size = sizes.pop()
    rows, skipped = {name: [] for name in teachers}, []
    expert_change = []
    for seed in opts.seeds:
        td, event = expert_episode(opts.task, seed, opts.max_steps, image_size)
        old = None if event is None or not event.applied else event.step - 1
        if old is None or old < 0 or old + 1 + max(opts.offsets) >= td.shape[0]:
            skipped.append(seed)
            continue
        for k in opts.offsets:
            new = old + 1 + k
            expert_change.append(float((td["action"][new, :3] - td["action"][old, :3]).norm()))
            for name, policy in policies.items():
                rows[name].append(
                    {
                        "seed": seed,
                        "offset": k,
                        "event_step": event.step,
                        "moved_m": round(event.moved, 4),
                        **swap_changes(policy, td, new, old, opts.draws),
                    }
                )
    summary = {
        "task": opts.task,
        "seeds": opts.seeds,
        "offsets": opts.offsets,
        "skipped_seeds": skipped,
        "expert_action_change": float(np.mean(expert_change)) if expert_change else None,
        "teachers": {
            name: {
                "checkpoint": teachers[name],
                "image_change": float(np.mean([r["image"] for r in rs])) if rs else None,
                "proprio_change": float(np.mean([r["proprio"] for r in rs])) if rs else None,
                "rows": rs,
            }
            for name, rs in rows.items()
        },
    }
    text = json.dumps(summary, indent=2)
    if opts.out:
        Path(opts.out).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.out).write_text(text + "\n")
    for name, s in summary["teachers"].items():
        print(
            f"{name}: image {s['image_change']}, proprio {s['proprio_change']} "
            f"(expert's own change {summary['expert_action_change']}, skipped {skipped})"
        )
    return summary


if __name__ == "__main__":
    run_cli(lambda: main(parse_options(RelianceOptions, description=__doc__)), out_flag="--out")
