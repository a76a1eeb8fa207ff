"""Write a behaviour-cloning run's loss history and curve from its trainer checkpoint.

The research log's ``results/teacher_<name>/`` folders (``history.json``, ``loss.png``) come from
this; the trainer checkpoint of ``train/pretrain.py --train-checkpoint`` keeps the history::

    python experiments/bc_history.py --name v8d --train-checkpoint $DATA/v8d/train_v8d.pt
    # -> results/teacher_v8d/history.json, results/teacher_v8d/loss.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ac2vla_rl.distill.report import loss_plot
from ac2vla_rl.models.checkpoint import load_checkpoint


def write_history(train_checkpoint: str | Path, out: str | Path, title: str) -> Path:
    """``history.json`` (the trainer's history and BC options) and ``loss.png`` into ``out``."""
    saved = load_checkpoint(train_checkpoint, "bc_trainer")
    history = list(saved["trainer"]["history"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"history": history, "metadata": saved.get("metadata", {})}
    (out / "history.json").write_text(json.dumps(record))
    loss_plot([h for h in history if "loss" in h], out / "loss.png", title=title)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", required=True, help="the run's name (results/teacher_<name>/)")
    ap.add_argument("--train-checkpoint", required=True, help="the run's trainer checkpoint")
    ap.add_argument("--out", default=None, help="folder (default: results/teacher_<name>)")
    args = ap.parse_args()
    out = write_history(
        args.train_checkpoint, args.out or f"results/teacher_{args.name}", f"teacher {args.name}"
    )
    print(out)


if __name__ == "__main__":
    main()
