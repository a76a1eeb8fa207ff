"""Recipe: does a teacher reproduce the expert's recoveries in a demonstration store?

An offline check before any closed-loop evaluation. In a disturbed store (``train/collect.py
--perturb default``) the expert goes back a phase when the object moved from under the gripper
(``DESCEND`` -> ``APPROACH``: :func:`ac2vla_rl.bc.recovery_age` marks those frames). A teacher
that will recover must, on those frames, move sideways as the expert does. Per teacher and set
of frames the recipe reports the teacher's mean first action (``--draws`` noise draws) against
the expert's, in x and y:

- ``gain``: the mean projection of the teacher's xy action on the expert's, over the expert's
  squared norm (1: as far as the expert, 0: not at all; from the summed dot products, so
  frames with a large expert move weigh more);
- ``cos``: the mean cosine between the two;
- ``teacher_xy`` and ``expert_xy``: the mean norms;
- ``beyond_half``: the share of single draws (frame x draw) whose projection on the expert's
  move goes more than half of it (whether a recovery mode is there but sampled too rarely).

The sets are ``recovery+K`` (the frame K steps after each recovery starts, for each
``--offsets`` K; ``recovery+0`` is the first observation that shows the move), ``before`` (the
frame before the recovery, still descending) and ``approach`` (each episode's frame
``--approach-step``, as a scale). Use a store the teachers were *not* trained on (another
``--seed``) to judge generalisation::

    python train/collect.py --out $DATA/demos_heldout_lift --tasks Lift --episodes 40 \\
        --perturb default --seed 80000 --workers 2
    python experiments/recovery_fit.py --demos $DATA/demos_heldout_lift \\
        --teachers shipped=ac2vla_rl/checkpoints/dense_teacher.pt \\
        --out results/recovery_fit/heldout_lift.json

About 20 s per teacher for 60 recoveries on two threads.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from perturbed_trace import first_actions  # noqa: E402
from teacher_tolerance import parse_teachers  # noqa: E402

from ac2vla_rl.bc import PHASE_KEY, recovery_age  # noqa: E402
from ac2vla_rl.cli import parse_options, run_cli  # noqa: E402
from ac2vla_rl.demos import load_demos  # noqa: E402
from ac2vla_rl.policy import DenseVLAPolicy  # noqa: E402


@dataclass
class RecoveryFitOptions:
    """Options of ``experiments/recovery_fit.py``."""

    demos: str = field(default="demos_disturbed", metadata={"help": "a demonstration store"})
    teachers: list[str] = field(
        default_factory=lambda: ["shipped=ac2vla_rl/checkpoints/dense_teacher.pt"],
        metadata={"help": "name=checkpoint pairs (or bare paths, named after the file)"},
    )
    offsets: list[int] = field(
        default_factory=lambda: [0, 2, 4],
        metadata={"help": "frames after each recovery's start that are asked (>= 0)"},
    )
    max_recoveries: int = field(
        default=60, metadata={"help": "recoveries asked (the store's first ones)"}
    )
    approach_step: int = field(
        default=5, metadata={"help": "the episode frame of the approach set (a scale)"}
    )
    draws: int = field(default=4, metadata={"help": "noise draws per mean action"})
    threads: int = field(default=2, metadata={"help": "torch intra-op threads"})
    out: str = field(default="", metadata={"help": "JSON file of the result (none: print)"})


def frame_sets(
    phase: torch.Tensor, episode: torch.Tensor, opts: RecoveryFitOptions
) -> dict[str, torch.Tensor]:
    """Frame indices per set (module docstring); every frame of a set lies in its episode.

    Examples:
        >>> import torch
        >>> from recovery_fit import RecoveryFitOptions, frame_sets
        >>> phase = torch.tensor([0, 0, 1, 1, 0, 0, 1, 2])
        >>> sets = frame_sets(phase, torch.zeros(8), RecoveryFitOptions(offsets=[0, 2]))
        >>> {k: v.tolist() for k, v in sets.items()}
        {'recovery+0': [4], 'recovery+2': [6], 'before': [3], 'approach': [5]}
    """
    episode = episode.reshape(-1).long()
    age = recovery_age(phase, episode)
    starts = torch.nonzero(age == 0).reshape(-1)[: opts.max_recoveries]
    sets: dict[str, torch.Tensor] = {}
    for k in opts.offsets:
        idx = starts + k
        idx = idx[idx < episode.numel()]
        sets[f"recovery+{k}"] = idx[episode[idx] == episode[idx - k]]
    sets["before"] = starts - 1
    first = torch.nonzero(torch.cat((torch.ones(1, dtype=torch.bool), episode[1:] != episode[:-1])))
    approach = first.reshape(-1) + opts.approach_step
    approach = approach[approach < episode.numel()]
    sets["approach"] = approach[episode[approach] == episode[approach - opts.approach_step]][
        : opts.max_recoveries
    ]
    return sets


def fit_stats(draws: torch.Tensor, expert: torch.Tensor) -> dict[str, float]:
    """``gain``, ``cos``, ``teacher_xy``, ``expert_xy`` of the mean over ``draws`` xy actions
    ``[D, N, 2]`` against the expert's ``[N, 2]``, and ``beyond_half`` over single draws
    (module docstring).

    Examples:
        >>> import torch
        >>> from recovery_fit import fit_stats
        >>> stats = fit_stats(torch.tensor([[[0.9, 0.0]], [[0.1, 0.0]]]), torch.tensor([[1.0, 0.0]]))
        >>> stats["gain"], stats["beyond_half"]
        (0.5, 0.5)
    """
    pred = draws.mean(0)
    dot = (pred * expert).sum(-1)
    sq = (expert * expert).sum(-1)
    cos = torch.nn.functional.cosine_similarity(pred, expert, dim=-1, eps=1e-8)
    per_draw = (draws * expert).sum(-1) / sq.clamp_min(1e-12)
    return {
        "gain": round(float(dot.sum() / sq.sum().clamp_min(1e-12)), 4),
        "cos": round(float(cos.mean()), 4),
        "teacher_xy": round(float(pred.norm(dim=-1).mean()), 4),
        "expert_xy": round(float(expert.norm(dim=-1).mean()), 4),
        "beyond_half": round(float((per_draw > 0.5).float().mean()), 4),
    }


def main(opts: RecoveryFitOptions) -> dict:
    """Ask every teacher on the store's recovery frames; return (and write) the summary."""
    if not opts.offsets or min(opts.offsets) < 0 or opts.draws < 1 or opts.max_recoveries < 1:
        raise ValueError(
            f"--offsets takes frames >= 0 after a recovery's start, --draws and "
            f"--max-recoveries >= 1; got {opts.offsets}, {opts.draws} and {opts.max_recoveries}"
        )
    torch.set_num_threads(opts.threads)
    teachers = parse_teachers(opts.teachers)
    rb = load_demos(opts.demos)
    frames = rb.storage[: len(rb)]
    if PHASE_KEY not in frames.keys():
        raise ValueError(f"the store at {opts.demos!r} has no {PHASE_KEY} per frame")
    sets = frame_sets(frames.get(PHASE_KEY), frames.get("episode"), opts)
    if not len(sets[f"recovery+{opts.offsets[0]}"]):
        raise ValueError(
            f"the store at {opts.demos!r} holds no recovery (collect it with --perturb default)"
        )
    summary = {
        "demos": opts.demos,
        "frames": {name: len(idx) for name, idx in sets.items()},
        "draws": opts.draws,
        "teachers": {},
    }
    for name, path in teachers.items():
        policy = DenseVLAPolicy.from_checkpoint(path)
        stats = {}
        for set_name, idx in sets.items():
            obs = frames[idx].select("pixels", "proprio", "task_id").clone()
            acts = first_actions(policy, obs, opts.draws)
            stats[set_name] = fit_stats(acts[..., :2], frames[idx]["action"][:, :2].float())
        summary["teachers"][name] = {"checkpoint": path, "sets": stats}
        cells = ", ".join(f"{k} gain {v['gain']:.2f} cos {v['cos']:.2f}" for k, v in stats.items())
        print(f"{name}: {cells}", flush=True)
    if opts.out:
        Path(opts.out).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.out).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


if __name__ == "__main__":
    run_cli(lambda: main(parse_options(RecoveryFitOptions, description=__doc__)), out_flag="--out")
