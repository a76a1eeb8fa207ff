"""Kill -9 at random points, and determinism, for the four scripts on tiny configs.

The pipeline is ``train/collect.py`` -> ``train/pretrain.py`` -> ``train/distill.py`` ->
``train/evaluate.py``, each on a tiny config. For each script:

1. two uninterrupted runs in fresh processes give the same result (the demos, checkpoints
   and metrics are equal): determinism;
2. a third run is killed with SIGKILL 5 times, each at a random time 0-1 s after that run
   first wrote to its output (so each restart makes progress before it dies; seeded, the seed
   is in the test output), and restarted each time; after every kill every file in the output
   is readable (checkpoints with ``torch.load(weights_only=True)``, JSON and JSON lines,
   memmapped folders, the demo store); the final restart completes and its result equals the
   uninterrupted run's.

A kill that comes after the restarted run already finished counts as no kill; the test asserts
at least 3 of the 5 killed a running process.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ac2vla_rl.demos import DemoStore
from ac2vla_rl.safe_load import load_tensordict_folder

pytestmark = [pytest.mark.reliability, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
KILLS = 5
TINY_MODEL = json.dumps(
    dict(
        d_model=32,
        n_heads=2,
        n_layers=2,
        head_width=32,
        head_heads=2,
        image_size=32,
    )
)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}


def _cmd(script: str, *flags: str) -> list[str]:
    return [sys.executable, str(REPO / "train" / f"{script}.py"), *flags]


def _temp(path: Path) -> bool:
    return any(part.endswith(".tmp") or part.startswith(".") for part in path.parts[-3:])


def assert_all_readable(root: Path) -> None:
    """Every non-temporary file under ``root`` reads back: memmapped folders without pickle,
    ``.pt`` files with ``weights_only=True``, JSON, and each demo store (its ``demos.json``'s
    folder) opened read-only."""
    if not root.exists():
        return
    for meta in root.rglob("meta.json"):
        folder = meta.parent
        if _temp(folder) or (folder.parent / "meta.json").exists():
            continue  # a temporary folder, or a sub-TensorDict of one read here
        load_tensordict_folder(folder)
    for path in root.rglob("*"):
        if not path.is_file() or _temp(path):
            continue
        if path.suffix == ".pt":
            torch.load(path, weights_only=True, map_location="cpu")
        elif path.suffix == ".json" and path.name != "meta.json":
            json.loads(path.read_text())
            if path.name == "demos.json":
                DemoStore(path.parent, readonly=True)
        elif path.suffix == ".jsonl":  # an evaluation's episode log: every line but a cut last
            lines = path.read_text().split("\n")
            for line in lines[:-1]:
                json.loads(line)


def _run(cmd: list[str], watch: Path, timeout: float = 600) -> tuple[float, float]:
    """Run to completion; return (seconds until ``watch`` first existed, total seconds)."""
    start = time.monotonic()
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = None
    while proc.poll() is None:
        if first is None and watch.exists():
            first = time.monotonic() - start
        if time.monotonic() - start > timeout:
            proc.kill()
            pytest.fail(f"{cmd} ran past {timeout} s")
        time.sleep(0.02)
    out, err = proc.communicate()
    assert proc.returncode == 0, err.decode()[-3000:]
    total = time.monotonic() - start
    return (total if first is None else first), total


def _newest_write(root: Path) -> float:
    """The newest file modification time under ``root``, while a script writes and deletes
    there (files and folders that vanish during the walk are skipped)."""
    newest = 0.0
    for folder, _, files in os.walk(root):
        for name in files:
            try:
                newest = max(newest, os.stat(os.path.join(folder, name)).st_mtime)
            except FileNotFoundError:
                pass
    return newest


def _killed_chain(cmd: list[str], out: Path, rng, timeout=600) -> list[bool]:
    """Start ``cmd``, wait until it has written something under ``out`` (so that the chain
    advances), then SIGKILL it a random 0-1 s later; ``KILLS`` times, checking every file under
    ``out`` after each kill; then run it to the end. Returns whether each kill was real (a run
    that finished before its kill time counts as none)."""
    kills = []
    for _ in range(KILLS):
        started = time.time()
        proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            while proc.poll() is None and _newest_write(out) < started:
                assert time.time() - started < timeout, f"{cmd} wrote nothing in {timeout} s"
                time.sleep(0.02)
            proc.wait(rng.uniform(0.0, 1.0))
            assert proc.returncode == 0, proc.stderr.read().decode()[-3000:]
            kills.append(False)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait(30)
            kills.append(True)
        finally:
            proc.stderr.close()
        assert_all_readable(out)
    done = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    assert_all_readable(out)
    return kills


def _timeless(record: dict) -> dict:
    """Without the entries that measure time (wall time, throughput)."""
    return {
        k: v
        for k, v in record.items()
        if "time" not in k and not k.endswith("_s") and "per_s" not in k
    }


def _store_frames(path: Path):
    store = DemoStore(path, readonly=True)
    data = store.storage.get(torch.arange(store.frames)).clone()
    return data, [_timeless(e) for e in store.meta["episodes"]]


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True, map_location="cpu")["state_dict"]


def _assert_same_state(a: Path, b: Path) -> None:
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def _eval_results(folder: Path) -> dict:
    keep = (
        "successes", "episode_success", "lengths", "flops_per_step", "cache_hit_rate",
        "cache_request_rate", "tokens_kept", "layers_run",
    )  # fmt: skip
    return {
        p.name: {k: v for k, v in json.loads(p.read_text()).items() if k in keep}
        for p in sorted(folder.glob("*.json"))
    }


@pytest.fixture(scope="module")
def rng():
    seed = random.SystemRandom().randrange(2**31)
    print(f"kill times drawn with random.Random({seed})")
    return random.Random(seed)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("kill9")


def _three_runs(work: Path, name: str, make_cmd, watch_name: str, rng):
    """Runs ``a`` and ``b`` uninterrupted and ``c`` killed; returns their folders (and
    ``"last_kill_landed"``: whether the final run followed a kill)."""
    folders = {run: work / f"{name}_{run}" for run in "abc"}
    first, total = _run(make_cmd(folders["a"]), folders["a"] / watch_name)
    _run(make_cmd(folders["b"]), folders["b"] / watch_name)
    kills = _killed_chain(make_cmd(folders["c"]), folders["c"], rng)
    landed = sum(kills)
    print(f"{name}: reference {total:.1f} s (first write at {first:.1f} s), {landed} kills")
    assert landed >= 3, f"only {landed} of {KILLS} kills landed while {name} was running"
    folders["last_kill_landed"] = kills[-1]
    return folders


@pytest.fixture(scope="module")
def collected(work, rng):
    def cmd(out: Path) -> list[str]:
        return _cmd(
            "collect", "--out", str(out / "demos"), "--tasks", "Lift", "--episodes", "5",
            "--image-size", "32", "--no-progress",
        )  # fmt: skip

    return _three_runs(work, "collect", cmd, "demos/demos.json", rng)


def test_collect_is_deterministic_and_survives_kill_9(collected):
    a, ep_a = _store_frames(collected["a"] / "demos")
    b, ep_b = _store_frames(collected["b"] / "demos")
    c, ep_c = _store_frames(collected["c"] / "demos")
    assert ep_a == ep_b == ep_c and len(ep_a) == 5
    keys = [sorted(map(str, td.keys(True, True))) for td in (a, b, c)]
    assert keys[0] == keys[1] == keys[2]
    assert (a == b).all() and (a == c).all()


@pytest.fixture(scope="module")
def pretrained(work, collected, rng):
    demos = collected["a"] / "demos"

    def cmd(out: Path) -> list[str]:
        return _cmd(
            "pretrain", "--demos", str(demos), "--out", str(out / "teacher.pt"),
            "--train-checkpoint", str(out / "teacher.train.pt"), "--model", TINY_MODEL,
            "--text-encoder", "hashed",
            "--steps", "40", "--batch-size", "8", "--checkpoint-every", "4",
            "--hash-frames", "32", "--warmup-steps", "4", "--eval-every", "0", "--no-progress",
        )  # fmt: skip

    return _three_runs(work, "pretrain", cmd, "teacher.train.pt", rng)


def test_pretrain_is_deterministic_and_survives_kill_9(pretrained):
    a, b, c = (pretrained[r] / "teacher.pt" for r in "abc")
    _assert_same_state(a, b)
    _assert_same_state(a, c)


@pytest.fixture(scope="module")
def distilled(work, pretrained, rng):
    teacher = pretrained["a"] / "teacher.pt"

    def cmd(out: Path) -> list[str]:
        return _cmd(
            "distill", "--teacher", str(teacher), "--out", str(out), "--rounds", "2",
            "--frames-per-round", "24", "--steps-per-round", "6", "--batch-pairs", "4",
            "--checkpoint-every", "2", "--hidden", "16", "--max-steps", "12",
            "--eval-episodes", "0", "--no-record", "--no-progress",
        )  # fmt: skip

    return _three_runs(work, "distill", cmd, "rounds/round_000", rng)


def test_distill_is_deterministic_and_survives_kill_9(distilled):
    a, b, c = (distilled[r] for r in "abc")
    _assert_same_state(a / "router.pt", b / "router.pt")
    _assert_same_state(a / "router.pt", c / "router.pt")
    losses = [
        _timeless(json.loads((f / "metrics.json").read_text())["final_losses"]) for f in (a, b, c)
    ]
    assert losses[0] == losses[1] == losses[2]
    history = [
        [
            _timeless(h)
            for h in torch.load(f / "trainer.pt", weights_only=True)["trainer"]["history"]
        ]
        for f in (a, b, c)
    ]
    assert history[0] == history[1] == history[2] and len(history[0]) > 0


def test_evaluate_is_deterministic_and_survives_kill_9(work, pretrained, distilled, rng):
    teacher = pretrained["a"] / "teacher.pt"
    router = distilled["a"] / "router.pt"  # routed: hits, tokens and layers vary by step

    def cmd(out: Path) -> list[str]:
        return _cmd(
            "evaluate", "--checkpoint", str(teacher), "--router", str(router),
            "--mode", "routed", "--tasks", "Lift", "--episodes", "20", "--max-steps", "8",
            "--threads", "1", "--out-dir", str(out),
        )  # fmt: skip

    # a rerun resumes from the task's episode log, written as each episode ends
    runs = _three_runs(work, "evaluate", cmd, "Lift_sighted_ac2_routed.episodes.jsonl", rng)
    a, b, c = (_eval_results(runs[r]) for r in "abc")
    assert len(a) == 1 and a == b == c
    assert not list(runs["c"].glob("*.jsonl"))  # the log is gone once the summary is written
    (summary,) = runs["c"].glob("*.json")
    if runs["last_kill_landed"]:  # the final run resumed the killed one, not started over
        assert json.loads(summary.read_text())["resumed_episodes"] > 0


@pytest.mark.reliability
def test_a_killed_writers_temporary_file_is_removed_by_the_next_save(tmp_path):
    from ac2vla_rl.models.checkpoint import atomic_save

    path = tmp_path / "trainer.pt"
    atomic_save({"step": 1}, path)
    stale = tmp_path / ".trainer.pt.abc123.tmp"  # what a kill during torch.save leaves
    stale.write_bytes(b"half a checkpoint")
    atomic_save({"step": 2}, path)
    assert not stale.exists() and torch.load(path, weights_only=True) == {"step": 2}
