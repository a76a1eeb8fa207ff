"""The comparison suite (``ac2vla_rl.eval.suite``, ``train/tables.py``): tuning rule, paired
differences, resumable blocks of episodes, interleaved latency and the whole command on a tiny
teacher."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config

from ac2vla_rl.eval import suite
from ac2vla_rl.eval.suite import (
    NotStored,
    Setting,
    SuiteOptions,
    choose_setting,
    main_settings,
    paired_difference,
    pareto_front,
    run_settings,
    run_suite,
    runner,
    sweep_settings,
    tuning_grids,
)
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.policy import DenseVLAPolicy

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def teacher(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("suite") / "teacher.pt"
    torch.manual_seed(0)
    model = DenseVLA(tiny_vla_config(image_size=32)).eval()
    with torch.no_grad():  # a non-zero head, so actions depend on the features
        for p in model.head.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    DenseVLAPolicy(model).save_checkpoint(path)
    return path


# -- pure functions ------------------------------------------------------------------------------
def test_tuning_keeps_the_best_success_within_the_share_tolerance_of_ac2():
    cands = {
        "cheap": {"success": 0.5, "flops_share": 0.30},
        "dear": {"success": 0.9, "flops_share": 0.60},
        "near": {"success": 0.6, "flops_share": 0.40},
    }
    assert choose_setting(cands, ac2_share=0.25, share_tolerance=0.15) == "near"
    assert choose_setting(cands, ac2_share=0.25, share_tolerance=0.40) == "dear"
    # a tie in success goes to the cheaper candidate
    tie = {"a": {"success": 0.5, "flops_share": 0.3}, "b": {"success": 0.5, "flops_share": 0.2}}
    assert choose_setting(tie, ac2_share=0.25) == "b"


def test_tuning_falls_back_to_the_cheapest_candidates_when_none_is_near_ac2():
    cands = {
        "k0.2": {"success": 0.3, "flops_share": 0.55},
        "k0.4": {"success": 0.5, "flops_share": 0.65},
        "k0.6": {"success": 0.8, "flops_share": 0.90},
    }
    # nothing within 0.15 of ac2's 0.25: among those within 0.15 of the cheapest (0.55)
    assert choose_setting(cands, ac2_share=0.25, share_tolerance=0.15) == "k0.4"
    with pytest.raises(ValueError, match="at least one candidate"):
        choose_setting({}, 0.25)


def test_paired_difference_is_the_mean_of_per_episode_differences_with_its_interval():
    d = paired_difference([True, True, True, False], [False, True, False, False])
    assert d["diff"] == pytest.approx(0.5)
    sd = torch.tensor([1.0, 0.0, 1.0, 0.0]).std().item()
    assert d["ci95"] == pytest.approx([0.5 - 1.959964 * sd / 2, 0.5 + 1.959964 * sd / 2])
    assert paired_difference([True], [True])["ci95"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="differ in number"):
        paired_difference([True], [True, False])


def test_pareto_front_keeps_only_undominated_points():
    pts = [(1.0, 0.9), (1.5, 0.8), (1.4, 0.7), (2.0, 0.5), (1.9, 0.4)]
    assert pareto_front(pts) == [0, 1, 3]
    # lower is better on x (a FLOPs share)
    shares = [(0.9, 0.9), (0.5, 0.8), (0.6, 0.7), (0.3, 0.5)]
    assert pareto_front(shares, higher_x_better=False) == [3, 1, 0]


def test_the_main_table_has_every_method_the_issue_names():
    names = [s.name for s in main_settings({})]
    assert names == [
        "dense",
        "ac2",
        "ac2-no-cache",
        "ac2-no-layers",
        "ac2-no-tokens",
        "fastv-style",
        "visual-similarity-cache",
        "static-layer-drop",
        "visual-only",
        "chunk-stride-4",
        "chunk-stride-8",
    ]
    rows = {s.name: s for s in main_settings({"fastv-style": {"keep_ratio": 0.2}})}
    assert rows["chunk-stride-8"].routing == {"method": "chunk-stride", "stride": 8}
    assert rows["chunk-stride-8"].router == "none"
    assert rows["ac2-no-cache"].routing == {"tau_cache": 1.0}
    assert rows["fastv-style"].routing == {"method": "fastv-style", "keep_ratio": 0.2}
    assert rows["fastv-style"].router == "none" and rows["dense"].dense
    grids = tuning_grids(6)
    assert {tuple(g["static_drop"]) for g in grids["static-layer-drop"]} == {(5,), (4,), (3, 4)}


def test_sweeps_turn_one_axis_on_and_the_other_two_off():
    sw = sweep_settings(6)
    assert [v for v, _ in sw["keep_ratio"]] == [0.2, 0.3, 0.4, 0.6, 0.8]
    assert all(s.routing["mode"] == "tokens" for _, s in sw["keep_ratio"])
    assert [s.routing["num_layers_skipped"] for _, s in sw["layers_run"]] == [3, 2, 1, 0]
    assert all(s.routing["mode"] == "cache" for _, s in sw["tau_cache"])
    assert [s.routing["stride"] for _, s in sw["stride"]] == [1, 2, 4, 8, 12]
    assert all(s.routing["method"] == "chunk-stride" for _, s in sw["stride"])
    with pytest.raises(ValueError, match="outside 1..6"):
        sweep_settings(6, sweeps={"layers_run": [7]})
    with pytest.raises(ValueError, match="unknown sweep axis"):
        sweep_settings(6, sweeps={"depth": [1]})


def test_the_methods_option_keeps_named_rows_and_refuses_unknown_ones_or_no_dense(tmp_path):
    opts = SuiteOptions(out=str(tmp_path), methods=["dense", "chunk-stride-8"], phases=["report"])
    with pytest.raises(ValueError, match="accepted: dense, ac2"):
        run_suite(SuiteOptions(out=str(tmp_path), methods=["dense", "ac3"], phases=["report"]))
    with pytest.raises(ValueError, match="methods must include dense"):
        run_suite(SuiteOptions(out=str(tmp_path), methods=["ac2"], phases=["report"]))
    (tmp_path / "tuning.json").write_text('{"chosen": {}, "rule": "-", "candidates": {}}')
    res = run_suite(opts)  # nothing stored: every table is missing, nothing runs
    assert "main" in res["missing"] and "perturbed main" in res["missing"]
    with pytest.raises(ValueError, match="unknown suites"):
        SuiteOptions(suites=["noisy"])


def test_the_readme_table_shows_both_suites_between_the_markers_and_nothing_else(tmp_path):
    row = {"success": 0.8, "success_ci": [0.7, 0.9], "flops_share": 0.125, "speedup": 5.0}
    dense = {**row, "flops_share": 1.0, "speedup": 1.0}
    pert = {**row, "success": 0.4, "paired_vs_dense": {"diff": 0.1, "ci95": [0.0, 0.2]}}
    results = {
        "methods": {"dense": dense, "chunk-stride-8": row},
        "perturbed": {"dense": {**dense, "success": 0.3}, "chunk-stride-8": pert},
        "episodes": {"main": [10000, 10049], "tasks": ["Lift"]},
        "machine": {"cpu": "cpu", "cores": 2, "torch": "2"},
        "command": "python train/tables.py",
        "missing": [],
    }
    readme = tmp_path / "README.md"
    readme.write_text("# x\n<!-- tables:begin -->\nold\n<!-- tables:end -->\ntail\n")
    suite.write_readme_table(readme, results)
    text = readme.read_text()
    assert text.startswith("# x\n<!-- tables:begin -->\nMade by `python train/tables.py`")
    assert "| chunk-stride-8 | 80% / 40% | - / +10 (+0 to +20) | 12.5% | 5.00x |" in text
    assert "old" not in text and text.endswith("<!-- tables:end -->\ntail\n")
    readme.write_text("no markers")
    with pytest.raises(ValueError, match="has no <!-- tables:begin -->"):
        suite.write_readme_table(readme, results)


def test_bad_settings_and_options_are_refused_with_what_is_accepted():
    with pytest.raises(ValueError, match="unknown routing options \\['keep'\\]; accepted"):
        Setting("x", routing={"keep": 0.4})
    with pytest.raises(ValueError, match="takes no routing options"):
        Setting("x", dense=True, routing={"keep_ratio": 0.4})
    with pytest.raises(ValueError, match="unknown phases \\['plots'\\]; accepted: tune"):
        SuiteOptions(phases=["plots"])
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        SuiteOptions(episodes=0)
    with pytest.raises(ValueError, match="latency_rounds must be >= 2"):
        SuiteOptions(latency_rounds=1)
    with pytest.raises(ValueError, match="unknown tasks \\['Lfit'\\]; accepted: Lift"):
        SuiteOptions(tasks=["Lfit"])


# -- episodes on the real env, a tiny teacher ----------------------------------------------------
def _settings():
    return [
        Setting("dense", dense=True),
        Setting("tokens", router="none", routing={"mode": "tokens"}),
    ]


def test_stored_blocks_are_reused_and_a_changed_setting_runs_again(teacher, tmp_path, monkeypatch):
    kw = dict(teacher=teacher, out=tmp_path, block=1, max_steps=3)
    first = run_settings(_settings(), ["Lift"], 2, 0, **kw)
    assert first["dense"]["Lift"]["seeds"] == [0, 1]
    assert first["tokens"]["Lift"]["lengths"] == [3, 3]
    stored = sorted(p.name for p in (tmp_path / "episodes" / "tokens").iterdir())
    assert stored == ["Lift_0_1.json", "Lift_1_1.json"]

    calls = []
    real = runner._worker_block

    def counting(setting, *args):
        calls.append(setting.name)
        return real(setting, *args)

    monkeypatch.setattr(runner, "_worker_block", counting)
    again = run_settings(_settings(), ["Lift"], 2, 0, **kw)
    assert calls == [] and again == first
    assert run_settings(_settings(), ["Lift"], 2, 0, stored_only=True, **kw) == first
    changed = [
        Setting("dense", dense=True),
        Setting("tokens", router="none", routing={"mode": "tokens", "keep_ratio": 0.2}),
    ]
    run_settings(changed, ["Lift"], 2, 0, **kw)
    assert calls == ["tokens", "tokens"]  # the dense blocks were stored with the same spec
    with pytest.raises(NotStored):
        run_settings(_settings(), ["Lift"], 3, 0, stored_only=True, **kw)


def test_a_report_keeps_the_rows_that_are_stored_and_names_the_others(teacher, tmp_path):
    (tmp_path / "tuning.json").write_text('{"chosen": {}, "rule": "-", "candidates": {}}')
    kw = dict(teacher=str(teacher), out=str(tmp_path), tasks=["Lift"], episodes=1, block=1)
    kw.update(max_steps=2, workers=1, progress=False, suites=["perturbed"])
    kw.update(perturb="steps=1-1,cm=5-5", perturbed_episodes=1, sweep_layers=[2], grid_layers=[2])
    run_suite(SuiteOptions(**kw, phases=["main"], methods=["dense", "chunk-stride-4"]))
    res = run_suite(
        SuiteOptions(**kw, phases=["report"], methods=["dense", "chunk-stride-4", "chunk-stride-8"])
    )
    assert list(res["perturbed"]) == ["dense", "chunk-stride-4"]
    assert "perturbed main: chunk-stride-8" in res["missing"]
    assert res["episodes"]["perturbed"] == [10_000, 10_000]


def test_a_crashed_run_keeps_its_finished_blocks_and_resumes_to_the_same_result(
    teacher, tmp_path, monkeypatch
):
    kw = dict(teacher=teacher, block=1, max_steps=3)
    straight = run_settings(_settings(), ["Lift"], 2, 5, out=tmp_path / "straight", **kw)
    real = runner._worker_block
    done = []

    def crash_on_third(setting, *args):
        if len(done) == 2:
            raise KeyboardInterrupt("killed")
        done.append(setting.name)
        return real(setting, *args)

    monkeypatch.setattr(runner, "_worker_block", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        run_settings(_settings(), ["Lift"], 2, 5, out=tmp_path / "killed", **kw)
    stored = list((tmp_path / "killed" / "episodes").rglob("*.json"))
    assert len(stored) == 2 and all(
        json.loads(p.read_text())["success"] is not None for p in stored
    )
    monkeypatch.setattr(runner, "_worker_block", real)
    resumed = run_settings(_settings(), ["Lift"], 2, 5, out=tmp_path / "killed", **kw)
    assert resumed == straight


def test_a_sweep_reuses_the_same_episodes_stored_under_a_main_row_name(
    teacher, tmp_path, monkeypatch
):
    calls = []

    def stub(setting, teacher_, task, indices, seed, env_options, threads):
        calls.append(setting.name)
        return [(i % 2 == 0, 3, {"flops_per_step": float(i)}) for i in indices]

    monkeypatch.setattr(runner, "_worker_block", stub)
    kw = dict(teacher=teacher, block=2, max_steps=3)
    row = Setting("chunk-stride-8", routing={"method": "chunk-stride", "stride": 8})
    main = run_settings([row], ["Lift"], 4, 0, out=tmp_path / "main", **kw)
    same = Setting("sweep-stride=8", routing={"method": "chunk-stride", "stride": 8})
    other = Setting("sweep-stride=4", routing={"method": "chunk-stride", "stride": 4})
    swept = run_settings(
        [same, other], ["Lift"], 2, 0, out=tmp_path / "sweeps", reuse=[tmp_path / "main"], **kw
    )
    assert calls == ["chunk-stride-8", "chunk-stride-8", "sweep-stride=4"]  # stride 8 not rerun
    assert (
        swept["sweep-stride=8"]["Lift"]["success"] == main["chunk-stride-8"]["Lift"]["success"][:2]
    )
    copied = json.loads((tmp_path / "sweeps/episodes/sweep-stride=8/Lift_0_2.json").read_text())
    assert copied["spec"]["name"] == "sweep-stride=8"
    assert copied["reused_from"].endswith("main/episodes/chunk-stride-8/Lift_0_2.json")
    # another spec (other env options) is not the same episodes
    calls.clear()
    run_settings(
        [same],
        ["Lift"],
        2,
        0,
        out=tmp_path / "p",
        reuse=[tmp_path / "main"],
        env_kwargs={"perturb": "default"},
        **kw,
    )
    assert calls == ["sweep-stride=8"]


def test_blocks_run_block_then_task_then_setting_so_a_cut_off_run_holds_a_balanced_table(
    teacher, tmp_path, monkeypatch
):
    calls = []

    def stub(setting, teacher_, task, indices, seed, env_options, threads):
        calls.append((indices[0], task, setting.name))
        if len(calls) == 5:  # cut off in the third block
            raise KeyboardInterrupt("killed")
        return [(True, 1, {"flops_per_step": 1.0}) for _ in indices]

    monkeypatch.setattr(runner, "_worker_block", stub)
    kw = dict(teacher=teacher, out=tmp_path, block=2, max_steps=3)
    with pytest.raises(KeyboardInterrupt):
        run_settings(_settings(), ["Lift", "Door"], 6, 0, **kw)
    assert calls == [
        (0, "Lift", "dense"),
        (0, "Lift", "tokens"),
        (0, "Door", "dense"),
        (0, "Door", "tokens"),
        (2, "Lift", "dense"),
    ]
    # the first block of every task and setting is stored: 2 episodes each report alone
    part = run_settings(_settings(), ["Lift", "Door"], 2, 0, stored_only=True, **kw)
    assert {n: {t: r["seeds"] for t, r in v.items()} for n, v in part.items()} == {
        n: {"Lift": [0, 1], "Door": [0, 1]} for n in ("dense", "tokens")
    }


@pytest.mark.slow
def test_two_workers_give_the_same_episodes_as_one(teacher, tmp_path):
    kw = dict(teacher=teacher, block=1, max_steps=3)
    one = run_settings(_settings(), ["Lift"], 2, 0, out=tmp_path / "one", **kw)
    two = run_settings(_settings(), ["Lift"], 2, 0, out=tmp_path / "two", workers=2, **kw)
    for name in one:
        assert two[name]["Lift"]["success"] == one[name]["Lift"]["success"]
        assert two[name]["Lift"]["lengths"] == one[name]["Lift"]["lengths"]
        flops = [s["flops_per_step"] for s in one[name]["Lift"]["stats"]]
        assert [s["flops_per_step"] for s in two[name]["Lift"]["stats"]] == flops


def test_latency_interleaves_the_settings_and_drops_the_warm_up_round(
    teacher, tmp_path, monkeypatch
):
    import ac2vla_rl.viz.record as record

    order = []
    real = record.record_episode

    def logged(env, policy, logger, *, seed, **kw):
        order.append((policy.policy.__class__.__name__, seed))
        return real(env, policy, logger, seed=seed, **kw)

    monkeypatch.setattr(record, "record_episode", logged)
    lat = suite.measure_latency(
        _settings(),
        ["Lift"],
        teacher=teacher,
        rounds=3,
        steps=4,
        seed=7,
        out=tmp_path,
        progress=False,
    )
    # round r runs every setting once, the order rotated by r, seed 7 + r
    assert order == [
        ("DenseVLAPolicy", 7),
        ("RoutedVLAPolicy", 7),
        ("RoutedVLAPolicy", 8),
        ("DenseVLAPolicy", 8),
        ("DenseVLAPolicy", 9),
        ("RoutedVLAPolicy", 9),
    ]
    for name in ("dense", "tokens"):
        assert lat[name]["steps"] == 2 * 4  # the warm-up round is not counted
        assert 0 < lat[name]["mean_ms"] <= lat[name]["p90_ms"] * 4
    order.clear()
    again = suite.measure_latency(
        _settings(),
        ["Lift"],
        teacher=teacher,
        rounds=3,
        steps=4,
        seed=7,
        out=tmp_path,
        progress=False,
        stored_only=True,
    )
    assert order == [] and again == lat


@pytest.mark.slow
def test_the_command_writes_results_table_plots_and_a_recording_then_rebuilds_them(
    teacher, tmp_path
):
    out = tmp_path / "tables"
    args = [
        sys.executable,
        str(REPO / "train" / "tables.py"),
        "--teacher",
        str(teacher),
        "--router",
        "none",
        "--visual-only-router",
        "none",
        "--out",
        str(out),
        "--tasks",
        "Lift",
        "--episodes",
        "2",
        "--tune-episodes",
        "1",
        "--sweep-episodes",
        "1",
        "--grid-episodes",
        "1",
        "--block",
        "2",
        "--workers",
        "1",
        "--max-steps",
        "3",
        "--sweep-keeps",
        "0.4",
        "--sweep-layers",
        "2",
        "--sweep-taus",
        "0.2",
        "--sweep-strides",
        "2",
        "--perturb",
        "steps=1-1,cm=5-5",
        "--grid-keeps",
        "0.4",
        "--grid-layers",
        "2",
        "3",
        "--latency-rounds",
        "2",
        "--latency-steps",
        "3",
        "--figure-task",
        "Lift",
        "--no-progress",
    ]
    subprocess.run(args, check=True, capture_output=True, text=True, timeout=900)
    res = json.loads((out / "results.json").read_text())
    assert res["missing"] == []
    assert list(res["methods"]) == [s.name for s in main_settings({})]
    for m in res["methods"].values():
        for key in (
            "success",
            "success_ci",
            "speedup",
            "flops_share",
            "latency_ms",
            "latency_p90_ms",
            "cache_hit_rate",
            "tokens_kept",
            "layers_run",
            "per_task",
        ):
            assert key in m, key
        assert list(m["per_task"]) == ["Lift"] and m["episodes"] == 2
    assert res["methods"]["dense"]["speedup"] == pytest.approx(1.0)
    assert res["methods"]["dense"]["flops_share"] == pytest.approx(1.0)
    assert "paired_vs_ac2" in res["methods"]["visual-only"]
    assert set(res["sweeps"]) == {"keep_ratio", "layers_run", "tau_cache", "stride"}
    # the perturbed suite: the same rows, the stride sweep, the disturbance it ran
    assert list(res["perturbed"]) == list(res["methods"])
    assert res["perturbed"]["dense"]["flops_share"] == pytest.approx(1.0)
    assert res["perturbed"]["chunk-stride-4"]["speedup"] is not None
    assert set(res["perturbed_sweeps"]) == {"stride"}
    assert res["perturbation"]["Lift"] == {"window": [1, 1], "distance": [0.05, 0.05]}
    assert res["perturbed"]["dense"]["perturbed_episodes"] == 2
    assert "perturbed_episodes" not in res["methods"]["dense"]
    assert [(g["keep_ratio"], g["layer_count"]) for g in res["grid"]] == [(0.4, 2), (0.4, 3)]
    assert set(res["tuning"]["chosen"]) == {
        "fastv-style",
        "visual-similarity-cache",
        "static-layer-drop",
    }
    assert res["command"].startswith("python train/tables.py --teacher")
    assert res["machine"]["cores"] >= 1
    for name in ("table.md", "pareto.png", "fig4.png", "fig4.rrd"):
        assert (out / name).stat().st_size > 0, name
    table = (out / "table.md").read_text()
    assert "| visual-only |" in table and "Paired difference against `ac2`" in table
    assert "### Both suites" in table and "### Perturbed suite" in table
    # the report phase rebuilds the same tables from what is stored, running nothing
    (out / "results.json").unlink()
    rebuilt = subprocess.run(
        [*args, "--phases", "report"], check=True, capture_output=True, text=True, timeout=300
    )
    res2 = json.loads((out / "results.json").read_text())
    assert res2["methods"] == res["methods"] and res2["grid"] == res["grid"]
    assert res2["perturbed"] == res["perturbed"]
    assert "| visual-only |" in rebuilt.stdout


@pytest.mark.parametrize(
    "module", ["", ".settings", ".runner", ".stats", ".tuning", ".tables", ".figures"]
)
def test_docstring_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"ac2vla_rl.eval.suite{module}"))
    assert result.failed == 0 and result.attempted > 0


def test_the_readme_shows_the_headline_rows_and_says_when_a_simpler_method_wins():
    from ac2vla_rl.eval.suite.tables import readme_table, simplest_winner

    def row(success, share):
        return {"success": success, "success_ci": [0, 1], "flops_share": share, "speedup": 1.0}

    methods = {
        "dense": row(0.84, 1.0),
        "ac2": row(0.70, 0.25),
        "fastv-style": row(0.31, 0.66),
        "chunk-stride-8": row(0.77, 0.13),
        "ac2-no-layers": row(0.9, 0.2),  # an ablation: not a rival
    }
    results = {
        "methods": methods,
        "perturbed": {
            "dense": row(0.4, 1.0),
            "ac2": row(0.5, 0.25),
            "chunk-stride-8": row(0.3, 0.13),
        },
        "episodes": {"main": [0, 49], "tasks": ["Lift"]},
    }
    text = readme_table(results)
    assert "| ac2 |" in text and "| chunk-stride-8 |" in text and "fastv-style" not in text
    assert "All 5 methods" in text
    verdict = simplest_winner(results)
    assert "chunk-stride-8 beats ac2 on the standard suite (77% against 70%)" in verdict
    assert "ac2 leads on the perturbed suite (50%; the best other, chunk-stride-8, 30%)" in verdict
    assert verdict.endswith("A simpler method wins.")
    results["perturbed"]["chunk-stride-8"] = row(0.5, 0.13)
    assert "ac2 and chunk-stride-8 are level on the perturbed suite (50%)" in simplest_winner(
        results
    )
    methods["chunk-stride-8"] = row(0.6, 0.13)
    assert simplest_winner(results).endswith("No simpler method beats ac2.")
    assert simplest_winner({"methods": {"dense": row(0.8, 1.0)}}) == ""


def test_the_readme_names_the_machine_of_each_latency_group(tmp_path):
    import json

    from ac2vla_rl.eval.suite.latency import latency_machines
    from ac2vla_rl.eval.suite.tables import readme_table

    a = {"cpu": "Xeon", "cores": 2, "torch": "2.15"}
    b = {"cpu": "EPYC", "cores": 2, "torch": "2.16"}
    for folder, m in ((tmp_path / "latency", a), (tmp_path / "frontier" / "latency", b)):
        folder.mkdir(parents=True)
        for task in ("Lift", "Door"):
            (folder / f"{task}.json").write_text(json.dumps({"spec": {}, "ms": {}, "machine": m}))
    found = latency_machines(tmp_path, ["Lift", "Door", "Stack"])  # Stack: not stored
    assert found == {"methods": [a], "chunk-stride": [b]}
    text = readme_table({"latency_machines": found, "machine": {"cpu": "report box"}})
    assert "Xeon, 2 cores, torch 2.15 (router methods and baselines)" in text
    assert "EPYC, 2 cores, torch 2.16 (chunk-stride, beside its own dense run)" in text
    assert "report box" not in text
    assert "Machine: report box" in readme_table({"machine": {"cpu": "report box"}})
    one = readme_table({"latency_machines": {"methods": [a], "chunk-stride": [a]}})
    assert "Speed-ups measured on Xeon, 2 cores, torch 2.15 (every method)." in one
