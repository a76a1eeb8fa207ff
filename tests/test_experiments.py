"""The recipes in ``experiments/``, each run as a user runs it (a fresh process, from the
repository root) at a tiny size: a tiny teacher for the distillations, one short episode per
policy for the evaluations."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config
from tensordict import TensorDict

from ac2vla_rl.models import DenseVLA
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
#: appended to every train/distill.py command of a recipe: one tiny round on Lift
TINY_DISTILL = ["--rounds", "1", "--frames-per-round", "12", "--steps-per-round", "1"]
TINY_DISTILL += ["--batch-pairs", "2", "--max-steps", "6", "--tasks", "Lift", "--workers", "1"]
TINY_DISTILL += ["--no-progress"]
#: the tiny teachers have no vision-pool statistics to calibrate a new router's hash with
pytestmark = pytest.mark.filterwarnings("ignore:.*has no vision_pool_stats:UserWarning")


def recipe(name: str, *flags: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(REPO / "experiments" / f"{name}.py"), *flags]
    done = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=600)
    if check:
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    return done


@pytest.fixture
def teacher(tmp_path) -> Path:
    """A tiny dense teacher checkpoint (32-pixel images)."""
    torch.manual_seed(0)
    vla = DenseVLA(tiny_vla_config(image_size=32)).eval()
    path = tmp_path / "teacher.pt"
    DenseVLAPolicy(vla).save_checkpoint(path)
    return path


def test_router_eval_runs_dense_and_routed_and_tabulates_them(tmp_path):
    out = tmp_path / "eval"
    flags = ["--out-dir", str(out), "--tasks", "Lift", "--episodes", "1", "--max-steps", "4"]
    done = recipe("router_eval", *flags, "--workers", "1", "--", "--no-time-dense")
    assert (out / "Lift_sighted.json").is_file() and (
        out / "Lift_sighted_ac2_routed.json"
    ).is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["tasks"]) == {"Lift", "all"}
    assert summary["tasks"]["Lift"]["routed"]["episodes"] == 1
    assert "| Lift | 0/1 = 0%" in done.stdout and "| all |" in done.stdout


def test_router_eval_summarize_only_rebuilds_the_published_summary(tmp_path):
    published = REPO / "results" / "router_eval_stored"
    for path in published.glob("*_sighted*.json"):
        shutil.copy(path, tmp_path)
    done = recipe("router_eval", "--out-dir", str(tmp_path), "--summarize-only")
    assert (tmp_path / "summary.json").read_bytes() == (published / "summary.json").read_bytes()
    assert "| all | 171/200 = 86% (80-90%) | 137/200 = 68% (62-75%) | -17 |" in done.stdout


def test_reship_router_changes_only_the_routing_options_named(teacher, tmp_path):
    router = tmp_path / "router.pt"
    routed = RoutedVLAPolicy.from_checkpoint(teacher, None, hit_chunk="decode", cache_max_age=3)
    routed.save_router(router)
    out = tmp_path / "reshipped.pt"
    flags = ["--teacher", str(teacher), "--router", str(router), "--out", str(out)]
    done = recipe("reship_router", *flags, "--", "--hit-chunk", "stored")
    assert "'hit_chunk': 'stored'" in done.stdout
    before, after = torch.load(router, weights_only=True), torch.load(out, weights_only=True)
    assert after["routing"] == {**before["routing"], "hit_chunk": "stored"}
    assert all(torch.equal(v, after["state_dict"][k]) for k, v in before["state_dict"].items())
    assert "routing.hit_chunk set to 'stored'" in after["metadata"]["reshipped"]
    refused = recipe("reship_router", *flags[:4], check=False)  # no --out: refused
    assert refused.returncode == 2 and "--out is required" in refused.stderr
    refused = recipe(
        "reship_router", *flags, "--method", "visual-only", "--", "--tau-cache", "0.3", check=False
    )
    assert refused.returncode == 2 and "not 'visual-only'" in refused.stderr


@pytest.mark.slow
def test_distill_router_chains_three_stages_and_reships_the_last(teacher, tmp_path):
    runs = tmp_path / "runs"
    flags = ["--method", "visual-only", "--runs", str(runs), "--teacher", str(teacher)]
    recipe("distill_router", *flags, "--", *TINY_DISTILL)
    stage3 = torch.load(runs / "vo_stage3" / "router.pt", weights_only=True)
    assert stage3["metadata"]["distill_options"]["init_router"] == str(
        runs / "vo_stage2" / "router.pt"
    )
    assert stage3["config"]["hash_bits"] == 8 and stage3["routing"]["hit_chunk"] == "decode"
    shipped = torch.load(runs / "vo_router.pt", weights_only=True)
    assert shipped["routing"]["method"] == "visual-only"
    assert shipped["routing"]["hit_chunk"] == "stored"
    assert not shipped["config"]["action_context"]
    assert "experiments/distill_router.py" in shipped["metadata"]["reshipped"]


def test_budget_router_trains_the_head_alone_and_saves_its_threshold(teacher, tmp_path):
    init = tmp_path / "stage3.pt"
    policy = RoutedVLAPolicy.from_checkpoint(teacher, None, seed=0)
    policy.model.rekey(hash_bits=8, delta_max_norm=2.0)  # the stage-3 router's cache key
    policy.save_router(init)
    out = tmp_path / "budget" / "router.pt"
    flags = ["--teacher", str(teacher), "--init-router", str(init), "--run", str(tmp_path / "run")]
    done = recipe("budget_router", *flags, "--out", str(out), "--", *TINY_DISTILL)
    assert "'budget_gate': True" in done.stdout
    saved = torch.load(out, weights_only=True)
    assert saved["routing"]["tau_full"] == 0.7 and saved["config"]["budget_gate"]
    assert RoutedVLAPolicy.from_checkpoint(teacher, out).routing.tau_full == 0.7


def test_cross_machine_check_compares_rerun_episodes_with_the_stored_ones(tmp_path):
    flags = ["--tasks", "Lift", "--episodes", "1", "--max-steps", "4", "--workers", "1"]
    done = recipe("cross_machine_check", *flags, "--out", str(tmp_path))
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    pattern = r"(dense|ac2) Lift success (True|False) lengths \[4\] \[\d+\] flops (True|False)"
    assert len(lines) == 2 and all(re.fullmatch(pattern, line) for line in lines), lines


def test_teacher_tolerance_tabulates_each_teacher_against_its_own_dense_run(teacher, tmp_path):
    out = tmp_path / "tol"
    flags = ["--out-dir", str(out), "--teachers", f"a={teacher}", f"b={teacher}"]
    flags += ["--settings", "dense", "tokens-0.4", "--tasks", "Lift", "--episodes", "1"]
    done = recipe("teacher_tolerance", *flags, "--max-steps", "3", "--workers", "1")
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"a", "b"} and set(summary["a"]) == {"dense", "tokens-0.4"}
    assert summary["a"]["tokens-0.4"]["episodes"] == 1
    assert (out / "a" / "tokens-0.4").is_dir()
    assert "| tokens-0.4 | 0 (0/1 = 0%, +0) | 0 (0/1 = 0%, +0) |" in done.stdout
    bad = recipe("teacher_tolerance", "--settings", "nope", "--out-dir", str(out), check=False)
    assert bad.returncode != 0 and "unknown settings" in bad.stderr + bad.stdout


def test_offline_tolerance_sees_no_change_when_every_token_is_kept():
    sys.path.insert(0, str(REPO / "experiments"))
    sys.path.insert(0, str(REPO / "tests"))
    import teacher_offline_tolerance as offline
    from _bc_data import CFG, demos

    from ac2vla_rl.bc import BCDataset

    torch.manual_seed(0)
    model = DenseVLA(CFG).eval()
    batch = BCDataset.from_source(demos(), chunk_len=CFG.chunk_len).get(torch.arange(8))
    with torch.no_grad():
        full = offline.tolerance(model, batch, 1.0, seed=0)
        half = offline.tolerance(model, batch, 0.5, seed=0)
    for kind in ("spread", "random", "content", "router"):
        assert full[f"z_change_{kind}"] < 1e-3 and full[f"action_change_{kind}"] < 1e-6
        assert half[f"z_change_{kind}"] > 1e-3
    assert full["z_change_layers"] > 1e-3  # a third of the blocks skipped


def test_offline_tolerance_samples_only_the_named_tasks_frames():
    sys.path.insert(0, str(REPO / "experiments"))
    sys.path.insert(0, str(REPO / "tests"))
    import teacher_offline_tolerance as offline
    from _bc_data import demos

    from ac2vla_rl.bc import BCDataset

    data = BCDataset.from_source(demos(4, 5), chunk_len=2)  # episode e is task e % 4
    ids = data.frames.get("task_id").reshape(-1)
    pool = offline.task_frames(data, "PickPlaceCan")
    assert len(pool) == 5 and (ids[pool] == 2).all()
    assert len(offline.task_frames(data, "")) == len(data)
    with pytest.raises(ValueError, match="not a registered task"):
        offline.task_frames(data, "Pour")
    phased = BCDataset.from_source(demos(4, 10, phase=[0] * 8 + [2] * 2), chunk_len=2)
    groups = offline.phase_groups(phased, torch.arange(len(phased)))
    assert list(groups) == ["APPROACH", "GRASP"] and len(groups["GRASP"]) == 8
    assert list(offline.phase_groups(phased, torch.arange(10))) == ["APPROACH"]  # 2 GRASP frames


def test_perturbed_trace_refuses_a_bad_swap_before_running_the_episode(tmp_path):
    # a missing teacher would fail later: the bad pair must be what is reported
    done = recipe(
        "perturbed_trace",
        "--teacher",
        str(tmp_path / "none.pt"),
        "--swaps",
        "20-16",
        check=False,
    )
    assert done.returncode != 0
    assert "--swaps takes NEW:OLD pairs" in done.stderr + done.stdout
    assert "none.pt" not in done.stderr + done.stdout


def test_teacher_tolerance_shows_a_stopped_run_as_partial_not_as_not_run(tmp_path):
    out = tmp_path / "tol"
    for teacher, tasks in {"a": ["Lift", "Stack"], "b": ["Lift", "Stack", "Door"]}.items():
        (out / teacher / "dense").mkdir(parents=True)
        for i, task in enumerate(tasks):
            result = {"successes": 10 + i, "episodes": 20}
            (out / teacher / "dense" / f"{task}_sighted.json").write_text(json.dumps(result))
    flags = ["--out-dir", str(out), "--summarize-only", "--settings", "dense"]
    done = recipe(
        "teacher_tolerance", *flags, "--tasks", "Lift", "Stack", "Door", "--teachers", "a=x", "b=x"
    )
    assert "| 10 / 11 / - (21/40 = 52%, partial: 2 of 3 tasks) |" in done.stdout
    assert "| 10 / 11 / 12 (33/60 = 55%) |" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["a"]["dense"]["missing"] == ["Door"] and "missing" not in summary["b"]["dense"]


def test_input_reliance_asks_every_teacher_on_the_same_expert_states(teacher, tmp_path):
    out = tmp_path / "ir.json"
    flags = ["--teachers", f"a={teacher}", f"b={teacher}", "--seeds", "40001", "3"]
    flags += ["--offsets", "2", "--draws", "1", "--max-steps", "30", "--out", str(out)]
    recipe("input_reliance", *flags)
    summary = json.loads(out.read_text())
    a, b = summary["teachers"]["a"], summary["teachers"]["b"]
    assert [r["seed"] for r in a["rows"]] == [r["seed"] for r in b["rows"]]
    assert len(a["rows"]) + len(summary["skipped_seeds"]) == 2
    assert a["rows"] and a["image_change"] == b["image_change"] >= 0  # same teacher, same states
    assert summary["expert_action_change"] > 0
    short = flags[:3] + ["--seeds", "40001", "--max-steps", "4", "--out", str(out)]
    done = recipe("input_reliance", *short)
    assert json.loads(out.read_text())["skipped_seeds"] == [40001], done.stdout


def test_recovery_fit_asks_every_teacher_on_the_stores_recovery_frames(teacher, tmp_path):
    from ac2vla_rl.demos import DemoStore
    from tests.test_demos import _fake_episode

    store = DemoStore(tmp_path / "demos", pixels_shape=(3, 32, 32))
    for value in range(3):
        ep = _fake_episode(10, pixels=(3, 32, 32), value=value)
        ep["expert_phase"] = torch.tensor([0, 0, 1, 1, 0, 0, 1, 1, 2, 3])[:, None]
        store.append(ep, task="Lift")
    out = tmp_path / "fit.json"
    flags = ["--demos", str(tmp_path / "demos"), "--teachers", f"a={teacher}", f"b={teacher}"]
    flags += ["--offsets", "0", "3", "--draws", "1", "--threads", "1", "--out", str(out)]
    recipe("recovery_fit", *flags)
    summary = json.loads(out.read_text())
    # one recovery per episode (descend -> approach at frame 4); +3 is frame 7, same episode
    assert summary["frames"] == {"recovery+0": 3, "recovery+3": 3, "before": 3, "approach": 3}
    a, b = summary["teachers"]["a"]["sets"], summary["teachers"]["b"]["sets"]
    assert a == b and set(a["recovery+0"]) == {
        "gain",
        "cos",
        "teacher_xy",
        "expert_xy",
        "beyond_half",
    }
    # a store without recoveries is refused with the reason
    flat = DemoStore(tmp_path / "flat", pixels_shape=(3, 32, 32))
    flat.append(_fake_episode(6, pixels=(3, 32, 32)), task="Lift")
    done = recipe(
        "recovery_fit", "--demos", str(tmp_path / "flat"), "--teachers", str(teacher), check=False
    )
    assert done.returncode != 0 and "holds no recovery" in done.stderr


def test_split_at_moves_finds_the_cube_jump_and_keeps_the_frames_after_it(tmp_path):
    sys.path.insert(0, str(REPO / "experiments"))
    import split_at_moves

    from ac2vla_rl.demos import DemoStore, load_demos

    def episode(length: int, move: int | None):
        pixels = torch.zeros(length, 3, 84, 84, dtype=torch.uint8)
        for t in range(length):
            x = 20 + (30 if move is not None and t > move else 0)
            pixels[t, 0, 40:44, x : x + 4] = 200  # a red cube, moved after step `move`
        done = torch.zeros(length, 1, dtype=torch.bool)
        done[-1] = True
        return TensorDict(
            {
                "pixels": pixels,
                "proprio": torch.zeros(length, 9),
                "action": torch.zeros(length, 7),
                "task_id": torch.zeros(length, 1, dtype=torch.int64),
                "expert_phase": torch.zeros(length, 1, dtype=torch.int64),
                ("next", "reward"): torch.zeros(length, 1),
                ("next", "success"): done.clone(),
                ("next", "done"): done.clone(),
                ("next", "terminated"): done.clone(),
                ("next", "truncated"): torch.zeros(length, 1, dtype=torch.bool),
            },
            [length],
        )

    src = DemoStore(tmp_path / "src", pixels_shape=(3, 84, 84))
    src.append(episode(30, 12), task="Lift")
    src.append(episode(20, None), task="Lift")  # no move: kept whole
    summary = split_at_moves.main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "o")])
    assert summary["with_move"] == 1 and summary["frames"] == (30 - 13) + 20
    assert summary["move_step_min"] == summary["move_step_max"] == 12
    out = load_demos(tmp_path / "o").storage[:37]
    assert out["episode"][:17].eq(0).all() and out["step"][:17].tolist() == list(range(17))


def test_bc_history_writes_the_trainer_checkpoints_history_and_curve(tmp_path):
    from _bc_data import CFG, demos

    from ac2vla_rl.bc import BCOptions, train_bc

    ckpt = tmp_path / "train.pt"
    opts = BCOptions(steps=4, batch_size=4, log_every=1, checkpoint_path=str(ckpt), progress=False)
    result = train_bc(CFG, demos(), opts)
    recipe(
        "bc_history", "--name", "t", "--train-checkpoint", str(ckpt), "--out", str(tmp_path / "o")
    )
    record = json.loads((tmp_path / "o" / "history.json").read_text())
    assert [h["step"] for h in record["history"]] == [h["step"] for h in result.history]
    assert record["metadata"]["trained_steps"] == 4
    assert (tmp_path / "o" / "loss.png").stat().st_size > 0
