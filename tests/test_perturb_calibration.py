"""The perturbed suite's calibration rule (benchmarks/perturb_calibration.py)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from perturb_calibration import calibration_markdown, candidates, choose  # noqa: E402

from ac2vla_rl.envs.perturbation import resolve_perturbation  # noqa: E402


def test_candidates_lie_before_and_around_the_first_grasp_and_parse():
    specs = candidates(30)
    assert specs == [
        "steps=7-18,cm=4-6",
        "steps=7-18,cm=6-8",
        "steps=18-28,cm=4-6",
        "steps=18-28,cm=6-8",
    ]
    assert all(resolve_perturbation("Lift", s) is not None for s in specs)


def test_the_rule_keeps_experts_at_90_percent_then_the_largest_gap_then_the_later_row():
    rows = [
        {"spec": "a", "expert": 1.0, "dense": 0.5, "chunk_stride_8": 0.4},
        {"spec": "b", "expert": 0.8, "dense": 0.9, "chunk_stride_8": 0.1},  # experts fail
        {"spec": "c", "expert": 0.9, "dense": 0.6, "chunk_stride_8": 0.5},  # tie with a: later
    ]
    assert choose(rows) == "c"
    assert choose([{**rows[1]}]) is None


def test_the_calibration_table_marks_the_chosen_row():
    row = {
        "spec": "steps=1-2,cm=4-6",
        "expert": 1.0,
        "dense": 0.5,
        "chunk_stride_8": 0.2,
        "dense_minus_cs8": {"diff": 0.3, "ci95": [0.1, 0.5]},
    }
    out = {
        "seeds": [40000, 40009],
        "expert_noise": 0.0,
        "rule": "r",
        "tasks": {"Lift": {"candidates": [row], "chosen": row["spec"]}},
    }
    md = calibration_markdown(out)
    assert "| Lift | `steps=1-2,cm=4-6` | 100% | 50% | 20% | +30 (+10 to +50) | yes |" in md
