"""Recipe: distil a router with the shipped router's three stages, then re-save it as shipped.

Three chained runs of ``train/distill.py`` (``checkpoints/ROUTER.md``, "Data and training"), each
starting from the previous router; every stage's flags are the shipped stage's, with the options
of the code they ran on made explicit (stage 1: no cells, no age limit, the paper's ``decode``, a
new router's cache key then, 16 hash bits and Quant(||Delta a||) up to 1.0; stage 2 keeps that
key, stage 3 coarsens it to 8 bits and 2.0; ``decode`` in every stage). The last router is then
re-saved with ``hit_chunk="stored"`` (``experiments/reship_router.py``), as the shipped router
was.

What it produced: ``ac2vla_rl/checkpoints/visual_only_router.pt``
(``ac2vla_rl.DEFAULT_VISUAL_ONLY_ROUTER``, the tables' ``visual-only`` row: a router without the
action-context inputs a(t-1), step embedding and cache cue), about 40 minutes on 2 CPU cores;
each stage's ``metrics.json`` and ``loss.png`` are in ``results/visual_only/stage*/`` (the
script that ran then is listed in ``experiments/README.md``)::

    python experiments/distill_router.py --method visual-only --runs runs \\
        --out ac2vla_rl/checkpoints/visual_only_router.pt

``--method ac2`` runs the shipped router's three stages on today's code (the shipped router's
stage 1 ran at commit 893c2c2, whose reuse labels came from the previous frame; see
``results/visual_only/README.md``). ``--runs`` receives the run folders
``<prefix>_stage1..3`` (prefix ``vo`` or ``ac2``); each stage resumes when rerun. Flags after
``--`` are appended to every stage's ``train/distill.py`` command (later flags win), e.g.
``-- --rounds 1 --frames-per-round 16`` for a quick try.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from reship_router import reship

import ac2vla_rl
from ac2vla_rl.cli import parse_options, run_cli

REPO = Path(__file__).resolve().parents[1]
TASKS = ["Lift", "Stack", "PickPlaceCan", "Door"]


@dataclass
class DistillRouterOptions:
    """Options of ``experiments/distill_router.py`` (flags after ``--``: every stage's)."""

    method: str = field(default="visual-only", metadata={"help": "ac2 or visual-only"})
    runs: str = field(default="runs", metadata={"help": "folder of the three run folders"})
    out: str = field(
        default="", metadata={"help": "the re-saved router (empty: RUNS/<prefix>_router.pt)"}
    )
    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "frozen dense teacher"}
    )


def stages(method: str, runs: Path) -> list[list[str]]:
    """The three stages' ``train/distill.py`` flags (without the teacher and the extras)."""
    if method not in ("ac2", "visual-only"):
        raise ValueError(f"method must be ac2 or visual-only, got {method!r}")
    prefix = "vo" if method == "visual-only" else "ac2"
    run = [runs / f"{prefix}_stage{i}" for i in (1, 2, 3)]
    common = ["--method", method, "--workers", "2", "--eval-episodes", "0", "--no-record"]
    return [
        ["--out", str(run[0]), "--tasks", *TASKS, "--rounds", "4"]
        + ["--frames-per-round", "1600", "--steps-per-round", "300", "--teacher-rounds", "1"]
        + ["--token-weighting", "none", "--cache-max-age", "none", "--hit-chunk", "decode"]
        + ["--hash-bits", "16", "--delta-max-norm", "1.0", *common],
        ["--out", str(run[1]), "--tasks", *TASKS, "--rounds", "3"]
        + ["--frames-per-round", "1600", "--steps-per-round", "300", "--teacher-rounds", "1"]
        + ["--init-router", str(run[0] / "router.pt"), "--cache-max-age", "2"]
        + ["--hash-bits", "none", "--delta-max-norm", "none", "--hit-chunk", "decode", *common],
        ["--out", str(run[2]), "--tasks", "Lift", "Stack", "PickPlaceCan", "PickPlaceCan", "Door"]
        + ["--rounds", "3", "--frames-per-round", "2000", "--steps-per-round", "300"]
        + ["--teacher-rounds", "0", "--init-router", str(run[1] / "router.pt")]
        + ["--hash-bits", "8", "--delta-max-norm", "2.0", "--cache-max-age", "3"]
        + ["--hit-chunk", "decode", *common],
    ]


def main(argv: list[str] | None = None) -> str:
    argv = sys.argv[1:] if argv is None else argv
    i = argv.index("--") if "--" in argv else len(argv)
    opts = parse_options(DistillRouterOptions, argv[:i], description=__doc__.splitlines()[0])
    extra = argv[i + 1 :]
    runs = Path(opts.runs)
    flags = stages(opts.method, runs)
    for n, stage in enumerate(flags, 1):
        cmd = [sys.executable, str(REPO / "train" / "distill.py"), "--teacher", opts.teacher]
        print(f"stage {n}:", " ".join(cmd[1:] + stage + extra), flush=True)
        subprocess.run(cmd + stage + extra, check=True)
    last = Path(flags[-1][flags[-1].index("--out") + 1]) / "router.pt"
    prefix = "vo" if opts.method == "visual-only" else "ac2"
    out = opts.out or str(runs / f"{prefix}_router.pt")
    changed = reship(
        opts.teacher,
        last,
        out,
        {"hit_chunk": "stored"},
        "after distillation: experiments/distill_router.py",
        method=opts.method,
    )
    print("saved", out, "routing changes", changed, flush=True)
    return out


if __name__ == "__main__":
    run_cli(main)
