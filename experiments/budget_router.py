"""Recipe: the router with the token budget gate (stage 4; measured, not shipped).

Stage 4 of ``checkpoints/ROUTER.md`` ("Data and training", "The token budget gate"): a run of
``train/distill.py`` that trains the token budget gate's head alone on the stage-3 router (every
other weight frozen, only its loss term on; 3 rounds x 1,600 frames gathered by the student with
the gate at ``tau_full`` 0.3, 400 updates per round at lr 1e-2). The run's router is then saved
with the gate's threshold ``tau_full`` (0.7, chosen on the selection seeds 40000-40019) in its
routing options, after checking that every weight but the head's, the hash calibration and the
cache key are bit-identical to the router the run started from.

What it produced: ``results/router_budget/router.pt``, with the run's ``metrics.json`` and
``loss.png`` beside it (the run took 561 s on 2 CPU cores; the script that saved the router then
is listed in ``experiments/README.md``). ``experiments/router_eval.py`` made its closed-loop
table, in ``results/router_eval_budget/``::

    python experiments/budget_router.py --init-router ac2vla_rl/checkpoints/router.pt \\
        --run runs/router_budget2 --tau-full 0.7 --out results/router_budget/router.pt

The run started from the stage-3 router, whose weights are the shipped router's; the run's
options set every routing option. ``--no-train`` skips the run and saves from the router already
in ``--run``. Flags after ``--`` are appended to the run's ``train/distill.py`` command (later
flags win), e.g. ``-- --rounds 1 --frames-per-round 16`` for a quick try.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

import ac2vla_rl
from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.models.router import RouterConfig
from ac2vla_rl.policy import RoutedVLAPolicy

REPO = Path(__file__).resolve().parents[1]


@dataclass
class BudgetRouterOptions:
    """Options of ``experiments/budget_router.py`` (flags after ``--``: the run's)."""

    init_router: str = field(
        default=str(ac2vla_rl.DEFAULT_ROUTER),
        metadata={"help": "the router the run starts from (the stage-3 router)"},
    )
    run: str = field(default="runs/router_budget2", metadata={"help": "the run folder"})
    tau_full: float = field(default=0.7, metadata={"help": "the saved gate threshold"})
    out: str = field(default="runs/router_budget/router.pt", metadata={"help": "saved router"})
    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "frozen dense teacher"}
    )
    train: bool = field(default=True, metadata={"help": "run the stage-4 distillation first"})


def stage4(opts: BudgetRouterOptions) -> list[str]:
    """The stage-4 run's ``train/distill.py`` flags (``checkpoints/ROUTER.md``)."""
    return (
        ["--teacher", opts.teacher, "--out", opts.run, "--tasks", "Lift", "Stack"]
        + ["PickPlaceCan", "Door", "--rounds", "3", "--frames-per-round", "1600"]
        + ["--steps-per-round", "400", "--teacher-rounds", "0", "--workers", "2"]
        + ["--eval-episodes", "0", "--no-record", "--init-router", opts.init_router]
        + ["--budget-gate", "--train-only", "budget", "--tau-full", "0.3", "--lr", "0.01"]
        + ["--lambda-full", "1.0", "--lambda-eps", "0", "--lambda-z", "0", "--lambda-tokens", "0"]
        + ["--lambda-layers", "0", "--lambda-reuse", "0", "--lambda-temp", "0"]
    )


def save_budget_router(teacher: str, run: str, tau: float, out: str) -> dict:
    """Save the run's router with ``tau_full`` = ``tau`` to ``out``; check that only the budget
    head (and the config's and routing options' gate entries) differ from the run's initial
    router. Returns the config and routing changes."""
    trained = torch.load(run, weights_only=True)
    # the router the run started from (the stage-3 router, without the head)
    before = torch.load(trained["metadata"]["distill_options"]["init_router"], weights_only=True)
    if "budget_head.weight" in before["state_dict"]:
        raise ValueError("the run's initial router already has a budget gate: nothing to compare")
    policy = RoutedVLAPolicy.from_checkpoint(teacher, run, tau_full=tau)
    meta = {k: v for k, v in trained["metadata"].items() if k != "hash"}
    meta["saved"] = f"routing.tau_full set to {tau}: experiments/budget_router.py"
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    policy.save_router(out, metadata=meta)
    after = torch.load(out, weights_only=True)
    assert after["teacher"] == before["teacher"]
    new = set(after["state_dict"]) - set(before["state_dict"])
    assert new == {"budget_head.weight", "budget_head.bias"}, new
    for k, v in before["state_dict"].items():
        assert torch.equal(after["state_dict"][k], v), k
    for k in ("mean", "std"):
        assert torch.equal(after["metadata"]["hash"][k], before["metadata"]["hash"][k])
    # a config saved before a field was added reads back with that field's default
    old_config = RouterConfig.from_dict(before["config"]).to_dict()
    changed = {k: v for k, v in after["config"].items() if v != old_config.get(k)}
    assert set(changed) <= {"budget_gate", "budget_bias_init"}, changed
    assert changed.get("budget_gate") is True, changed
    routing = {k: v for k, v in after["routing"].items() if v != before["routing"].get(k)}
    assert after["routing"]["tau_full"] == tau, routing
    return {"config": changed, "routing": routing}


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    i = argv.index("--") if "--" in argv else len(argv)
    opts = parse_options(BudgetRouterOptions, argv[:i], description=__doc__.splitlines()[0])
    if opts.train:
        cmd = [sys.executable, str(REPO / "train" / "distill.py"), *stage4(opts), *argv[i + 1 :]]
        print("stage 4:", " ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True)
    changes = save_budget_router(
        opts.teacher, str(Path(opts.run) / "router.pt"), opts.tau_full, opts.out
    )
    print("saved", opts.out, changes, flush=True)
    return changes


if __name__ == "__main__":
    run_cli(main)
