"""Tests of demonstration collection, the demo store and loading (ac2vla_rl.demos)."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from ac2vla_rl import demos
from ac2vla_rl.demos import (
    FORMAT_VERSION,
    FRAME_KEYS,
    METADATA_FILE,
    DemoStore,
    collect_demos,
    load_demos,
    read_metadata,
)
from ac2vla_rl.envs import task_names

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


def _fake_episode(length: int, task_id: int = 0, pixels: tuple | None = (3, 8, 8), value=0):
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict(
        {
            "proprio": torch.full((length, 9), float(value)),
            "action": torch.randn(length, 7),
            "task_id": torch.full((length, 1), task_id, dtype=torch.int64),
            "expert_phase": torch.zeros(length, 1, dtype=torch.int64),
            ("next", "reward"): torch.zeros(length, 1),
            ("next", "success"): done.clone(),
            ("next", "done"): done.clone(),
            ("next", "terminated"): done.clone(),
            ("next", "truncated"): torch.zeros(length, 1, dtype=torch.bool),
        },
        [length],
    )
    if pixels is not None:
        td["pixels"] = torch.full((length, *pixels), value % 256, dtype=torch.uint8)
    return td


def _check_episode_layout(data: TensorDict, meta: dict) -> None:
    """Every stored episode is contiguous, whole, steps 0..T-1, done only on its last step."""
    assert data.shape[0] == meta["frames"]
    for record in meta["episodes"]:
        ep = data[record["start"] : record["start"] + record["length"]]
        assert (ep["episode"] == record["episode"]).all()
        assert torch.equal(ep["step"], torch.arange(record["length"]))
        done = ep["next", "done"].view(-1)
        assert done[-1] and not done[:-1].any()
        assert ep["next", "success"].view(-1)[-1]


def _assert_slices_stay_in_episodes(rb, slice_len: int, draws: int = 20) -> None:
    for _ in range(draws):
        batch = rb.sample()
        slices = batch.reshape(-1, slice_len)
        episode, step = slices["episode"], slices["step"]
        assert (episode == episode[:, :1]).all(), "a slice crossed an episode boundary"
        assert (step[:, 1:] - step[:, :-1] == 1).all(), "a slice is not consecutive"
        # the done flag can only be on a slice's last frame
        assert not slices["next", "done"][:, :-1].any()


@pytest.fixture(scope="module")
def five_per_task(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos5")
    summary = collect_demos(
        out, episodes_per_task=5, image_size=32, noise=0.5, seed=3, progress=False
    )
    return out, summary


@pytest.mark.slow
def test_collects_five_demos_per_task_and_reloads_with_episode_boundaries(five_per_task):
    out, summary = five_per_task
    assert summary["store"]["episodes"] == 20
    for task in task_names():
        assert summary["tasks"][task]["episodes"] == 5
    meta = read_metadata(out)
    store = DemoStore(out, readonly=True)
    data = store.storage.get(torch.arange(store.frames))
    _check_episode_layout(data, meta)
    assert data["pixels"].shape[1:] == (3, 32, 32) and data["pixels"].dtype == torch.uint8
    assert data["pixels"].float().std() > 10  # real images, not blank frames
    ids = [r["task"] for r in meta["episodes"]]
    assert {t: ids.count(t) for t in task_names()} == dict.fromkeys(task_names(), 5)
    for record in meta["episodes"]:
        task_id = data["task_id"][record["start"]].item()
        assert task_names()[task_id] == record["task"]
    assert json.loads((out / "summary.json").read_text())["episodes"] == 20

    rb = load_demos(out, batch_size=64, slice_len=16, strict_length=True)
    _assert_slices_stay_in_episodes(rb, 16)
    assert set(rb.sample().keys(True, True)) >= {"pixels", *FRAME_KEYS}


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:SliceSampler returned a short flat batch")
def test_slices_longer_than_short_episodes_still_stay_inside_them(five_per_task):
    out, _ = five_per_task
    rb = load_demos(out, batch_size=40, slice_len=40, strict_length=False)
    for _ in range(10):
        batch = rb.sample()
        # without strict length a batch may hold shorter slices: split where the episode or
        # the step sequence breaks, and check each piece lies in one episode
        ep, step = batch["episode"], batch["step"]
        breaks = (ep[1:] != ep[:-1]) | (step[1:] != step[:-1] + 1)
        starts = [0, *(breaks.nonzero().view(-1) + 1).tolist()]
        for a, b in zip(starts, [*starts[1:], len(ep)], strict=True):
            assert (ep[a:b] == ep[a]).all()
            assert not batch["next", "done"][a : b - 1].any()


def test_rerun_appends_until_the_requested_count(tmp_path):
    first = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=2, image_size=16, progress=False
    )
    assert first["episodes"] == 2
    before = DemoStore(tmp_path, readonly=True)
    old = before.storage.get(torch.arange(before.frames)).clone()
    again = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=2, image_size=16, progress=False
    )
    assert again["episodes"] == 0 and again["store"]["episodes"] == 2
    more = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=4, image_size=16, progress=False
    )
    assert more["episodes"] == 2 and more["tasks"]["Lift"]["episodes"] == 4
    after = DemoStore(tmp_path, readonly=True)
    data = after.storage.get(torch.arange(after.frames))
    assert (data[: before.frames] == old).all()  # earlier episodes untouched
    _check_episode_layout(data, after.meta)
    # the resumed run used fresh seeds: its first episode does not repeat the first run's
    firsts = [data["proprio"][r["start"]] for r in after.meta["episodes"]]
    assert not any(torch.equal(firsts[2], f) for f in firsts[:2])
    assert len(after.meta["runs"]) == 3


def test_interruption_mid_write_loses_only_that_episode(tmp_path, monkeypatch):
    """A crash between writing an episode's frames and committing its metadata (simulated by
    failing the third commit) leaves a partial tail that the next run discards."""
    real_write = demos._write_json_atomic
    commits = {"n": 0}

    def failing_write(path, data):
        if path.name == METADATA_FILE and data["frames"] > 0:
            commits["n"] += 1
            if commits["n"] == 3:
                raise KeyboardInterrupt("simulated crash")
        real_write(path, data)

    monkeypatch.setattr(demos, "_write_json_atomic", failing_write)
    with pytest.raises(KeyboardInterrupt):
        collect_demos(tmp_path, tasks=["Lift"], episodes_per_task=4, image_size=16, progress=False)
    monkeypatch.setattr(demos, "_write_json_atomic", real_write)

    meta = read_metadata(tmp_path)
    assert len(meta["episodes"]) == 2
    reopened = DemoStore(tmp_path, pixels_shape=(3, 16, 16))
    assert reopened.discarded_frames > 0  # the third episode's frames, uncommitted
    summary = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=4, image_size=16, progress=False
    )
    assert summary["store"]["episodes"] == 4
    store = DemoStore(tmp_path, readonly=True)
    assert store.discarded_frames == 0
    _check_episode_layout(store.storage.get(torch.arange(store.frames)), store.meta)
    tail = store.rows["episode"][store.frames :]
    assert (tail == -1).all()


def test_hook_interruption_then_rerun_completes(tmp_path):
    def stop_after_two(task, index):
        if index == 1:
            raise RuntimeError("stop")

    with pytest.raises(RuntimeError, match="stop"):
        collect_demos(
            tmp_path,
            tasks=["Door"],
            episodes_per_task=3,
            image_size=16,
            progress=False,
            on_commit=stop_after_two,
        )
    assert read_metadata(tmp_path)["tasks"]["Door"]["episodes"] == 2
    summary = collect_demos(
        tmp_path, tasks=["Door"], episodes_per_task=3, image_size=16, progress=False
    )
    assert summary["episodes"] == 1 and summary["store"]["episodes"] == 3


@pytest.mark.slow
def test_sigkilled_collect_script_resumes_to_the_requested_count(tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        str(REPO / "train" / "collect.py"),
        "--out",
        str(out),
        "--tasks",
        "Lift",
        "--episodes",
        "6",
        "--image-size",
        "32",
        "--no-progress",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if len(read_metadata(out)["episodes"]) >= 2:
                    break
            except (FileNotFoundError, ValueError):
                pass
            assert proc.poll() is None, "collect.py ended before it could be killed"
            time.sleep(0.05)
        else:
            pytest.fail("no episode committed in time")
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = len(read_metadata(out)["episodes"])
    assert 2 <= killed_at < 6
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout[done.stdout.index("{") :])
    assert summary["store"]["episodes"] == 6 and summary["episodes"] == 6 - killed_at
    store = DemoStore(out, readonly=True)
    data = store.storage.get(torch.arange(store.frames))
    _check_episode_layout(data, store.meta)
    assert (store.rows["episode"][store.frames :] == -1).all()
    rb = load_demos(out, batch_size=32, slice_len=8, strict_length=True)
    _assert_slices_stay_in_episodes(rb, 8)


def test_two_worker_collection_stores_whole_episodes(tmp_path):
    summary = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=3, image_size=16, workers=2, progress=False
    )
    assert summary["workers"] == 2 and summary["store"]["episodes"] == 3
    store = DemoStore(tmp_path, readonly=True)
    data = store.storage.get(torch.arange(store.frames))
    _check_episode_layout(data, store.meta)
    firsts = [data["proprio"][r["start"]] for r in store.meta["episodes"]]
    assert not torch.equal(firsts[0], firsts[1])  # the workers got different seeds


def test_failed_episodes_are_dropped_and_counted(tmp_path):
    # a 40-step horizon cuts off some of the expert's Lift episodes (they take 30-60 steps)
    summary = collect_demos(
        tmp_path,
        tasks=["Lift"],
        episodes_per_task=3,
        image_size=16,
        progress=False,
        env_kwargs={"horizon": 40},
        seed=1,
    )
    counts = summary["tasks"]["Lift"]
    assert counts["episodes"] == 3 and counts["failures"] >= 1
    assert counts["attempts"] == counts["episodes"] + counts["failures"]
    store = DemoStore(tmp_path, readonly=True)
    data = store.storage.get(torch.arange(store.frames))
    assert not data["next", "truncated"].any()
    _check_episode_layout(data, store.meta)


def test_dry_run_reports_success_and_writes_nothing(tmp_path):
    summary = collect_demos(
        tmp_path, tasks=["Lift"], episodes_per_task=3, dry_run=True, progress=False
    )
    assert summary["tasks"]["Lift"]["attempts"] == 3
    assert summary["tasks"]["Lift"]["success_rate"] == 1.0
    assert list(tmp_path.iterdir()) == []


def test_store_grows_its_capacity_and_keeps_the_episodes(tmp_path):
    store = DemoStore(tmp_path, pixels_shape=(3, 8, 8))
    lengths = [5, 7, 4, 9]
    for i, n in enumerate(lengths):
        store.append(_fake_episode(n, value=i + 1), task="Lift", capacity_hint=8)
    assert store.meta["capacity"] >= sum(lengths) > 8  # it grew (twice) from 8 frames
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("storage")) == [
        store.meta["storage_dir"]
    ]
    again = DemoStore(tmp_path, readonly=True)
    data = again.storage.get(torch.arange(again.frames))
    _check_episode_layout(data, again.meta)
    for i, r in enumerate(again.meta["episodes"]):
        assert (data["pixels"][r["start"] : r["start"] + r["length"]] == i + 1).all()


def test_store_rejects_another_image_size_and_readonly_writes(tmp_path):
    store = DemoStore(tmp_path, pixels_shape=(3, 8, 8))
    store.append(_fake_episode(3), task="Lift")
    with pytest.raises(ValueError, match="pixels of shape"):
        DemoStore(tmp_path, pixels_shape=(3, 16, 16))
    with pytest.raises(RuntimeError, match="read-only"):
        DemoStore(tmp_path, readonly=True).append(_fake_episode(3), task="Lift")
    with pytest.raises(RuntimeError):
        load_demos(tmp_path, batch_size=2).extend(_fake_episode(2))
    with pytest.raises(ValueError, match="lacks the keys"):
        store.append(_fake_episode(3).exclude("action"), task="Lift")


def test_load_demos_names_what_is_missing_or_incompatible(tmp_path):
    with pytest.raises(FileNotFoundError, match="no demonstration store"):
        load_demos(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=METADATA_FILE):
        load_demos(tmp_path)

    store = DemoStore(tmp_path / "nopix", pixels_shape=None)
    store.append(_fake_episode(4, pixels=None), task="Lift")
    with pytest.raises(ValueError, match="pixels"):
        load_demos(tmp_path / "nopix")
    assert load_demos(tmp_path / "nopix", required_keys=(), batch_size=2).sample()[
        "proprio"
    ].shape == (2, 9)

    meta_file = tmp_path / "nopix" / METADATA_FILE
    meta = json.loads(meta_file.read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version"):
        load_demos(tmp_path / "nopix", required_keys=())
    meta_file.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ValueError, match="not a demonstration store"):
        load_demos(tmp_path / "nopix", required_keys=())

    broken = DemoStore(tmp_path / "broken", pixels_shape=None)
    broken.append(_fake_episode(4, pixels=None), task="Lift")
    for leaf in (tmp_path / "broken" / "storage").glob("action.*"):
        leaf.unlink()
    meta = json.loads((tmp_path / "broken" / "storage" / "meta.json").read_text())
    del meta["action"]
    (tmp_path / "broken" / "storage" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="action"):
        load_demos(tmp_path / "broken", required_keys=())


def test_store_refuses_a_foreign_non_empty_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        DemoStore(tmp_path, pixels_shape=None)
    assert (tmp_path / "notes.txt").exists()


def test_readonly_store_never_writes_to_disk(tmp_path):
    store = DemoStore(tmp_path, pixels_shape=None)
    store.append(_fake_episode(4, pixels=None), task="Lift")
    for f in tmp_path.rglob("*.memmap"):
        f.chmod(0o444)
    ro = DemoStore(tmp_path, readonly=True)
    ro.rows["step"][0] = 99  # a copy-on-write page: the file keeps its value
    assert DemoStore(tmp_path, readonly=True).storage.get(0)["step"] == 0


def test_empty_store_cannot_be_sampled(tmp_path):
    DemoStore(tmp_path, pixels_shape=None).record_failure("Lift")
    with pytest.raises(ValueError, match="no episode"):
        load_demos(tmp_path, required_keys=())


def _load_collect_script():
    spec = importlib.util.spec_from_file_location("collect_script", REPO / "train" / "collect.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_collect_cli_flags_mirror_the_documented_options():
    script = _load_collect_script()
    import dataclasses

    fields = dataclasses.fields(script.CollectOptions)
    assert all(f.metadata.get("help") for f in fields)
    defaults = script.parse_options([])
    assert defaults == script.CollectOptions()
    assert defaults.tasks == task_names() and defaults.image_size == 84
    opts = script.parse_options(
        [
            "--tasks",
            "Lift",
            "--episodes",
            "3",
            "--image-size",
            "32",
            "--workers",
            "2",
            "--dry-run",
            "--no-progress",
            "--noise",
            "0",
        ]
    )
    assert (opts.tasks, opts.episodes, opts.image_size, opts.workers) == (["Lift"], 3, 32, 2)
    assert opts.dry_run and not opts.progress and opts.noise == 0.0


def test_collect_cli_defaults_are_collect_demos_defaults():
    import inspect

    script = _load_collect_script()
    params = inspect.signature(collect_demos).parameters
    defaults = script.CollectOptions()
    names = {"episodes": "episodes_per_task"}  # flag -> collect_demos argument, where they differ
    for flag in ("episodes", "image_size", "workers", "seed", "noise", "dry_run", "progress"):
        assert getattr(defaults, flag) == params[names.get(flag, flag)].default, flag
    assert params["tasks"].default is None and defaults.tasks == task_names()  # None: all


def test_the_displacement_flag_is_stored_when_the_first_episode_has_it(tmp_path):
    store = DemoStore(tmp_path / "moved", pixels_shape=(3, 8, 8))
    ep = _fake_episode(6)
    ep["next", "perturbed"] = torch.tensor([0, 0, 1, 0, 0, 0]).bool()[:, None]
    store.append(ep, task="Lift", capacity_hint=4)
    store.append(ep.clone(), task="Lift")  # grows the storage: the flag is kept
    assert ("next", "perturbed") in store.frame_keys
    frames = load_demos(tmp_path / "moved").storage[:12]
    assert frames["next", "perturbed"].reshape(-1).nonzero().reshape(-1).tolist() == [2, 8]
    with pytest.raises(ValueError, match=r"lacks the keys \['next.perturbed'\]"):
        store.append(_fake_episode(3), task="Lift")
    plain = DemoStore(tmp_path / "plain", pixels_shape=(3, 8, 8))
    plain.append(_fake_episode(3), task="Lift")
    plain.append(ep, task="Lift")  # a store without the flag ignores it
    assert ("next", "perturbed") not in plain.frame_keys
    assert ("next", "perturbed") not in load_demos(tmp_path / "plain").storage[:9].keys(True)
