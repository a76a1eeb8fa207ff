"""Recipe: what a dense teacher does when the object moves, step by step (one episode).

Runs one episode of a task, seeded as the evaluations seed it (``env.set_seed(seed)`` and the
policy's noise reseeded), on the perturbed suite by default, and writes a table of every
``--every``-th step: the end effector's position, the object's (robosuite's privileged
``object-state``, first three values), their difference, and the action taken. The first line
names the disturbance (its step and displacement). Where the object moved and the end
effector keeps heading for the old position, the teacher did not see the move or did not act
on it. ``--swaps NEW:OLD ...`` also asks which input the action at step NEW follows: the
mean first action (8 noise draws) on step NEW's observation, on it with step OLD's image
(before the move) and on it with step OLD's ``proprio``. Run from the repository root (about
30 s per Lift episode on one core)::

    python experiments/perturbed_trace.py --teacher ac2vla_rl/checkpoints/dense_teacher.pt \\
        --task Lift --seed 40001 --swaps 20:16 24:16 \\
        --out results/perturbed_trace/shipped_Lift_40001.txt
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.eval.success import make_eval_env
from ac2vla_rl.policy import DenseVLAPolicy


@dataclass
class TraceOptions:
    """Options of ``experiments/perturbed_trace.py``."""

    teacher: str = field(
        default="ac2vla_rl/checkpoints/dense_teacher.pt", metadata={"help": "teacher checkpoint"}
    )
    task: str = field(default="Lift", metadata={"help": "task name"})
    seed: int = field(default=40001, metadata={"help": "episode seed (a selection seed)"})
    perturb: str = field(default="default", metadata={"help": "none, or the perturbed suite"})
    max_steps: int = field(default=150, metadata={"help": "episode step limit"})
    every: int = field(default=4, metadata={"help": "write every N-th step"})
    swaps: list[str] = field(
        default_factory=list,
        metadata={"help": "NEW:OLD step pairs: the action at NEW with OLD's image or proprio"},
    )
    out: str = field(default="", metadata={"help": "text file for the trace (none: print)"})


def trace_lines(td, every: int) -> list[str]:
    """One line per ``every``-th step of rollout ``td``: eef, object, object - eef, action."""
    eef = td["proprio"][:, :3].numpy()
    obj = td["object_state"][:, :3].numpy()
    act = td["action"].numpy()
    lines = ["step | eef xyz | object xyz | object - eef | action"]
    for t in range(0, td.shape[0], every):
        cells = (eef[t], obj[t], obj[t] - eef[t], act[t])
        lines.append(f"{t} | " + " | ".join(np.array2string(c, precision=3) for c in cells))
    return lines


def first_actions(policy: DenseVLAPolicy, obs, draws: int) -> torch.Tensor:
    """The policy's first action on ``obs`` (one frame or a batch) per seeded noise draw,
    stacked along a new first dimension of size ``draws``."""
    acts = []
    for k in range(draws):
        policy.reset_noise(1000 + k)
        with torch.no_grad():
            acts.append(policy(obs.clone())["action"])
    return torch.stack(acts)


def mean_action(policy: DenseVLAPolicy, obs, draws: int = 8) -> np.ndarray:
    """The policy's first action on ``obs``, averaged over ``draws`` seeded noise draws."""
    return first_actions(policy, obs, draws).mean(0).numpy()


def parse_swaps(swaps: list[str], steps: int) -> list[tuple[int, int]]:
    """``"NEW:OLD"`` strings as ``(new, old)`` step pairs, each below ``steps``; checked before
    the episode runs, so a bad pair costs no rollout.

    Examples:
        >>> parse_swaps(["20:16", "24:16"], 150)
        [(20, 16), (24, 16)]
    """
    pairs = []
    for pair in swaps:
        new, _, old = pair.partition(":")
        if not (new.isdigit() and old.isdigit()) or max(int(new), int(old)) >= steps:
            raise ValueError(
                f"--swaps takes NEW:OLD pairs of step indices below {steps} (e.g. 20:16), "
                f"got {pair!r}"
            )
        pairs.append((int(new), int(old)))
    return pairs


def swapped_observations(td, new: int, old: int) -> tuple:
    """Step ``new``'s observation as it is, with step ``old``'s ``pixels`` and with step
    ``old``'s ``proprio`` (the three inputs of a swap)."""
    obs, before = td[new], td[old]
    image, proprio = obs.clone(), obs.clone()
    image["pixels"] = before["pixels"]
    proprio["proprio"] = before["proprio"]
    return obs, image, proprio


def swap_lines(policy: DenseVLAPolicy, td, swaps: list[str]) -> list[str]:
    """For each ``"NEW:OLD"``: the mean action at step NEW on its own observation, with step
    OLD's ``pixels`` and with step OLD's ``proprio`` (which input the action follows)."""
    lines = ["swap NEW:OLD | action at NEW | with OLD's image | with OLD's proprio"]
    for (new, old), pair in zip(parse_swaps(swaps, td.shape[0]), swaps, strict=True):
        cells = [mean_action(policy, x) for x in swapped_observations(td, new, old)]
        lines.append(f"{pair} | " + " | ".join(np.array2string(c, precision=3) for c in cells))
    return lines


def main(opts: TraceOptions) -> list[str]:
    """Run the episode and return (and write to ``opts.out``) the trace's lines."""
    torch.set_num_threads(1)
    parse_swaps(opts.swaps, opts.max_steps)  # a bad pair fails now, not after the episode
    policy = DenseVLAPolicy.from_checkpoint(opts.teacher)
    perturb = None if opts.perturb == "none" else opts.perturb
    env = make_eval_env(opts.task, perturb=perturb, max_steps=opts.max_steps)
    try:
        env.set_seed(opts.seed)
        policy.reset_noise(opts.seed)
        with torch.no_grad():
            td = env.rollout(opts.max_steps, policy, break_when_any_done=True)
        event = env.base_env.last_perturbation
    finally:
        env.close()
    head = {
        "teacher": opts.teacher,
        "task": opts.task,
        "seed": opts.seed,
        "disturbance": event.as_dict() if event is not None else None,
        "success": bool(td["next", "success"].any()),
        "length": int(td.shape[0]),
    }
    lines = [json.dumps(head), *trace_lines(td, opts.every)]
    if opts.swaps:
        lines += swap_lines(policy, td, opts.swaps)
    if opts.out:
        Path(opts.out).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.out).write_text("\n".join(lines) + "\n")
    else:
        print("\n".join(lines))
    return lines


if __name__ == "__main__":
    run_cli(lambda: main(parse_options(TraceOptions, description=__doc__)), out_flag="--out")
