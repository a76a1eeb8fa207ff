"""Bad inputs: each is refused (or, for out-of-range action values, clipped) with a one-line error
that names the problem and the accepted values. ``docs/BAD_INPUTS.md`` lists exactly these
cases (a test checks the two agree), and what the scripts print for them (``error: ...``, exit
status 2; :func:`ac2vla_rl.cli.run_cli`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from ac2vla_rl.cli import error_line, run_cli
from ac2vla_rl.demos import METADATA_FILE, DemoStore, load_demos
from ac2vla_rl.envs import RobosuiteEnv
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.policy.dense import load_dense_vla
from ac2vla_rl.policy.routed import load_router
from tests.test_demos import _fake_episode
from tests.test_distill import _tiny_run_options, tiny_teacher

pytestmark = pytest.mark.reliability
REPO = Path(__file__).resolve().parents[1]
TABLE = REPO / "docs" / "BAD_INPUTS.md"


@dataclass
class Case:
    """One bad input: ``call(ctx)`` must raise ``error`` with a message matching ``match``."""

    id: str
    call: Callable[[dict], object]
    error: type[BaseException]
    match: str


def _step(env, action):
    td = env.reset()
    td["action"] = action
    return env.step(td)


def _teacher_file(ctx: dict) -> Path:
    path = ctx["tmp"] / "teacher.pt"
    if not path.exists():
        DenseVLAPolicy(tiny_teacher()).save_checkpoint(path)
    return path


def _edited_teacher(ctx: dict, name: str, edit: Callable[[dict], None]) -> Path:
    data = torch.load(_teacher_file(ctx), weights_only=True)
    edit(data)
    path = ctx["tmp"] / name
    torch.save(data, path)
    return path


def _truncated(ctx: dict) -> Path:
    blob = _teacher_file(ctx).read_bytes()
    path = ctx["tmp"] / "truncated.pt"
    path.write_bytes(blob[: len(blob) // 2])
    return path


def _garbage(ctx: dict) -> Path:
    path = ctx["tmp"] / "garbage.pt"
    path.write_bytes(os.urandom(4096))
    return path


def _other_teachers_router(ctx: dict) -> Path:
    path = ctx["tmp"] / "router_of_another_teacher.pt"
    from dataclasses import replace

    from ac2vla_rl.models import DenseVLA

    other_cfg = replace(tiny_teacher().config, n_layers=2)
    RoutedVLAPolicy(DenseVLA(other_cfg).eval()).save_router(path)
    return path


def _store(ctx: dict, name: str) -> Path:
    path = ctx["tmp"] / name
    if not path.exists():
        DemoStore(path, pixels_shape=(3, 8, 8)).append(_fake_episode(4), task="Lift")
    return path


def _store_of_version(ctx: dict, version: int) -> Path:
    path = _store(ctx, f"demos_v{version}")
    meta_file = path / METADATA_FILE
    meta = json.loads(meta_file.read_text())
    meta["format_version"] = version
    meta_file.write_text(json.dumps(meta))
    return path


def _foreign_folder(ctx: dict) -> Path:
    path = ctx["tmp"] / "holiday_photos"
    path.mkdir(exist_ok=True)
    (path / "beach.jpg").write_bytes(b"\xff\xd8")
    return path


def _distill_with_other_options(ctx: dict):
    from ac2vla_rl.distill.trainer import _checkpoint, distill, make_student

    opts = _tiny_run_options(ctx["tmp"], "distill_run")
    policy = make_student(opts)
    optimizer = torch.optim.AdamW(policy.model.router.parameters())
    _checkpoint(Path(opts.out) / "trainer.pt", policy, optimizer, 0, 0, opts, [])
    return distill(_tiny_run_options(ctx["tmp"], "distill_run", lr=opts.lr * 2))


def _bc_with_another_config(ctx: dict):
    from dataclasses import replace

    from ac2vla_rl.bc import BCOptions, train_bc

    cfg = tiny_teacher().config
    ckpt = ctx["tmp"] / "bc_trainer.pt"
    opts = BCOptions(steps=1, batch_size=2, checkpoint_path=str(ckpt), progress=False)
    data = _fake_episode(6, pixels=(3, cfg.image_size, cfg.image_size))
    train_bc(cfg, data, opts)
    return train_bc(replace(cfg, d_model=cfg.d_model * 2), data, opts)


def _tables(argv: list[str]):
    """``train/tables.py``'s options from ``argv``, and the settings they describe."""
    from ac2vla_rl.cli import parse_options
    from ac2vla_rl.eval.suite import SuiteOptions, sweep_settings

    opts = parse_options(SuiteOptions, argv)
    return sweep_settings(6, sweeps={"layers_run": opts.sweep_layers})


CASES = [
    # actions given to the env
    Case(
        "action-shape",
        lambda c: _step(c["env"], torch.zeros(6)),
        ValueError,
        r"action has shape \(6,\); expected \(7,\)",
    ),
    Case(
        "action-dtype",
        lambda c: _step(c["env"], torch.zeros(7, dtype=torch.int64)),
        ValueError,
        r"dtype torch.int64; expected a floating-point dtype",
    ),
    Case(
        "action-nan",
        lambda c: _step(c["env"], torch.full((7,), float("nan"))),
        ValueError,
        r"NaN or inf.*accepted: finite values",
    ),
    Case(
        "action-inf",
        lambda c: _step(c["env"], torch.full((7,), float("inf"))),
        ValueError,
        r"NaN or inf.*accepted: finite values",
    ),
    # names
    Case(
        "task-unknown",
        lambda c: RobosuiteEnv("Lfit", pixels=False),
        KeyError,
        r"unknown task 'Lfit'.*registered tasks: Lift, Stack, PickPlaceCan, Door",
    ),
    Case(
        "robot-unknown",
        lambda c: RobosuiteEnv("Lift", robot="Robbie", pixels=False),
        ValueError,
        r"unknown robot 'Robbie'; robosuite robots: .*Panda",
    ),
    Case(
        "method-unknown",
        lambda c: RoutingConfig(method="magic"),
        ValueError,
        r"unknown method 'magic'; accepted: .*ac2",
    ),
    Case(
        "mode-unknown",
        lambda c: RoutingConfig(mode="turbo"),
        ValueError,
        r"unknown mode 'turbo': use 'dense', 'routed'",
    ),
    Case(
        "policy-mode-unknown",
        lambda c: RoutedVLAPolicy(tiny_teacher(), mode="turbo"),
        ValueError,
        r"unknown mode 'turbo'",
    ),
    Case(
        "suite-task-unknown",
        lambda c: _tables(["--tasks", "Lfit"]),
        ValueError,
        r"unknown tasks \['Lfit'\]; accepted: Lift",
    ),
    Case(
        "suite-phase-unknown",
        lambda c: _tables(["--phases", "plots"]),
        ValueError,
        r"unknown phases \['plots'\]; accepted: tune",
    ),
    # knobs out of range
    Case(
        "keep-ratio-above-1",
        lambda c: RoutingConfig(keep_ratio=1.5),
        ValueError,
        r"keep_ratio must be a ratio in \(0, 1\] or an int count, got 1.5",
    ),
    Case(
        "keep-ratio-zero",
        lambda c: RoutingConfig(keep_ratio=0.0),
        ValueError,
        r"keep_ratio must be a ratio in \(0, 1\]",
    ),
    Case(
        "layers-skipped-all",
        lambda c: RoutedVLAPolicy(tiny_teacher(), routing=RoutingConfig(num_layers_skipped=3)),
        ValueError,
        r"num_layers_skipped must be in \[0, 2\], got 3",
    ),
    Case(
        "layers-run-above-depth",
        lambda c: _tables(["--sweep-layers", "7", "--phases", "sweeps"]),
        ValueError,
        r"layers run 7 is outside 1..6|layers_run 7 is outside 1..6",
    ),
    Case(
        "tau-cache-above-1",
        lambda c: RoutingConfig(tau_cache=1.5),
        ValueError,
        r"tau_cache must be in \[0, 1\], got 1.5",
    ),
    Case(
        "image-size-tiny",
        lambda c: RobosuiteEnv("Lift", image_size=4),
        ValueError,
        r"image_size 4 is out of range; accepted: \d+ to \d+ pixels",
    ),
    Case(
        "horizon-zero",
        lambda c: RobosuiteEnv("Lift", horizon=0, pixels=False),
        ValueError,
        r"horizon must be a positive number of steps, got 0",
    ),
    Case(
        "episodes-zero",
        lambda c: _tables(["--episodes", "0"]),
        ValueError,
        r"episodes must be >= 1",
    ),
    # checkpoints
    Case(
        "checkpoint-missing",
        lambda c: load_dense_vla(c["tmp"] / "nope.pt"),
        FileNotFoundError,
        r"no checkpoint file at .*nope.pt",
    ),
    Case(
        "checkpoint-truncated",
        lambda c: load_dense_vla(_truncated(c)),
        ValueError,
        r"not a readable torch checkpoint \(corrupt or truncated\?\)",
    ),
    Case(
        "checkpoint-corrupt",
        lambda c: load_dense_vla(_garbage(c)),
        ValueError,
        r"not a readable torch checkpoint \(corrupt or truncated\?\)",
    ),
    Case(
        "checkpoint-another-kind",
        lambda c: load_dense_vla(_other_teachers_router(c)),
        ValueError,
        r"has format 'ac2vla_rl.router'; expected 'ac2vla_rl.dense_vla'",
    ),
    Case(
        "checkpoint-another-version",
        lambda c: load_dense_vla(_edited_teacher(c, "v9.pt", lambda d: d.update(version=9))),
        ValueError,
        r"has format version 9; this code reads version 1",
    ),
    Case(
        "checkpoint-another-config",
        lambda c: load_dense_vla(
            _edited_teacher(
                c, "cfg.pt", lambda d: d["config"].update(d_model=2 * d["config"]["d_model"])
            )
        ),
        ValueError,
        r"do not fit",
    ),
    Case(
        "router-another-teacher",
        lambda c: load_router(_other_teachers_router(c), tiny_teacher().config),
        ValueError,
        r"is a router for another teacher \(config fingerprint",
    ),
    # demo stores
    Case(
        "demos-another-image-size",
        lambda c: DemoStore(_store(c, "demos"), pixels_shape=(3, 16, 16)),
        ValueError,
        r"holds pixels of shape \[3, 8, 8\]; this run would write \[3, 16, 16\]",
    ),
    Case(
        "demos-another-version",
        lambda c: load_demos(_store_of_version(c, 99)),
        ValueError,
        r"format_version 99.*reads",
    ),
    Case(
        "demos-not-a-store",
        lambda c: DemoStore(_foreign_folder(c), pixels_shape=None),
        ValueError,
        r"holds no demos.json but is not empty",
    ),
    Case(
        "demos-missing",
        lambda c: load_demos(c["tmp"] / "no_demos"),
        FileNotFoundError,
        r"no demonstration store",
    ),
    # resuming with other settings
    Case(
        "distill-resume-other-options",
        _distill_with_other_options,
        ValueError,
        r"cannot resume .*these options differ from the run's: lr",
    ),
    Case(
        "bc-resume-other-config",
        _bc_with_another_config,
        ValueError,
        r"cannot resume .*its VLAConfig differs",
    ),
]


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    env = RobosuiteEnv("Lift", pixels=False)
    yield {"env": env, "tmp": tmp_path_factory.mktemp("bad_inputs")}
    env.close()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_with_one_line_naming_it(ctx, case):
    with pytest.raises(case.error, match=case.match) as info:
        case.call(ctx)
    line = error_line(info.value)
    assert line.startswith("error: ") and "\n" not in line
    assert re.search(case.match, line), line


def test_out_of_range_actions_are_clipped_to_the_unit_box(ctx):
    """Values outside [-1, 1] are clipped (robosuite's controller clips its input): a step with
    3x the action lands exactly where the clipped action does."""
    env = ctx["env"]
    action = torch.tensor([0.9, -0.7, 0.5, 0.2, -0.3, 0.4, 1.0])

    def after(a):
        env.set_seed(11)
        return _step(env, a)["next", "proprio"]

    scaled = after(3 * action)
    assert torch.equal(after(3 * action), scaled)  # a seeded reset and step repeat exactly
    assert torch.equal(after((3 * action).clamp(-1, 1)), scaled)
    assert not torch.equal(after(action), scaled)  # the step does depend on the action


def test_a_script_prints_one_line_and_exits_2_on_bad_input(capsys):
    def main():
        RoutingConfig(keep_ratio=2.0)

    with pytest.raises(SystemExit) as stop:
        run_cli(main)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: keep_ratio must be a ratio in (0, 1] or an int count, got 2.0"

    def bug():
        raise ZeroDivisionError("a bug, not an input")

    with pytest.raises(ZeroDivisionError):  # bugs keep their traceback
        run_cli(bug)


def test_the_docs_table_lists_every_case():
    rows = re.findall(r"^\|\s*`([a-z0-9-]+)`\s*\|", TABLE.read_text(), flags=re.M)
    extra = {"action-out-of-range", "output-read-only", "output-full"}
    assert sorted(rows) == sorted([c.id for c in CASES] + list(extra))
    assert len(rows) >= 25


def _read_only(folder: Path) -> None:
    """Make ``folder`` read-only: permissions for a normal user; for root (whom permissions do
    not stop), a read-only bind mount of it onto itself."""
    if os.geteuid() != 0:
        for p in [folder, *folder.rglob("*")]:
            p.chmod(p.stat().st_mode & ~0o222)
        return
    import subprocess

    done = subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"root without mount rights cannot make a read-only folder: {done.stderr!r}")
    subprocess.run(["mount", "-o", "remount,ro,bind", str(folder)], check=True)


def _writable(folder: Path) -> None:
    if os.geteuid() != 0:
        for p in [folder, *folder.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)
        return
    import subprocess

    subprocess.run(["umount", str(folder)], check=True)


def test_readonly_output_folder_is_refused_and_keeps_what_it_holds(tmp_path):
    store = tmp_path / "demos"
    DemoStore(store, pixels_shape=(3, 8, 8)).append(_fake_episode(4), task="Lift")
    before = {p: p.read_bytes() for p in store.rglob("*") if p.is_file()}
    _read_only(store)
    try:
        with pytest.raises(OSError) as info:
            DemoStore(store, pixels_shape=(3, 8, 8)).append(_fake_episode(4), task="Lift")
        assert "read-only" in error_line(info.value)
    finally:
        _writable(store)
    assert {p: p.read_bytes() for p in store.rglob("*") if p.is_file()} == before
    assert DemoStore(store, readonly=True).num_episodes == 1
    shutil.rmtree(store)


@pytest.fixture
def file_size_limit():
    """``limit(n)``: from then on until the test ends, no file may grow past ``n`` bytes (a full
    disk, as a size-limited folder would give, without needing mount rights)."""
    import resource
    import signal

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of being killed

    def limit(n: int) -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, hard))

    yield limit
    resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    signal.signal(signal.SIGXFSZ, old)


def test_full_output_folder_is_refused_and_keeps_what_it_holds(tmp_path, file_size_limit):
    from ac2vla_rl.models.checkpoint import atomic_save, load_checkpoint, save_checkpoint

    ckpt = tmp_path / "teacher.pt"
    save_checkpoint(ckpt, "teacher", config={"a": 1}, state_dict={"w": torch.ones(4)})
    store = tmp_path / "demos"
    DemoStore(store, pixels_shape=(3, 8, 8)).append(_fake_episode(4), task="Lift", capacity_hint=4)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}

    file_size_limit(64 * 1024)
    with pytest.raises(OSError) as info:  # a checkpoint too big for the space left
        atomic_save({"w": torch.zeros(1 << 16)}, ckpt)
    assert error_line(info.value).startswith("error: no space left")
    with pytest.raises(OSError) as info:  # an episode that needs the store to grow
        DemoStore(store, pixels_shape=(3, 8, 8)).append(
            _fake_episode(2000), task="Lift", capacity_hint=4000
        )
    assert error_line(info.value).startswith("error: no space left")
    file_size_limit(1 << 40)

    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert {p: after.get(p) for p in before} == before, "a file written before was changed"
    assert load_checkpoint(ckpt, "teacher")["state_dict"]["w"].tolist() == [1.0] * 4
    assert DemoStore(store, readonly=True).num_episodes == 1
    leftovers = [p for p in after if p not in before]
    assert not [p for p in leftovers if p.suffix == ".tmp"], leftovers


def test_an_episode_log_on_a_full_disk_keeps_its_episodes(tmp_path, file_size_limit):
    from ac2vla_rl.eval import EpisodeLog

    path = tmp_path / "Lift_sighted.episodes.jsonl"
    log = EpisodeLog(path, {"seed": 0})
    log.add(0, (True, 40, {"flops_per_step": 1.0}))
    log.add(1, (False, 150, {"flops_per_step": 2.0}))
    before = path.read_bytes()
    file_size_limit(len(before))  # no room for one more line
    with pytest.raises(OSError) as info:
        log.add(2, (True, 38, {"flops_per_step": 3.0}))
    file_size_limit(1 << 40)
    log.close()
    # evaluate.py's output flag is --out-dir
    assert error_line(info.value, "--out-dir").startswith("error: no space left")
    assert "pick another --out-dir, then rerun" in error_line(info.value, "--out-dir")
    assert path.read_bytes().startswith(before)
    assert sorted(EpisodeLog(path, {"seed": 0}).done) == [0, 1]  # a cut line is dropped


@pytest.fixture
def small_folder(tmp_path):
    """A 512 KiB tmpfs mounted at ``tmp_path / "small"`` (root with mount rights only): a disk
    that really fills, where a sparse memmap file would die with SIGBUS on writing."""
    import subprocess

    folder = tmp_path / "small"
    folder.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(folder)]
    if os.geteuid() != 0 or subprocess.run(mount, capture_output=True).returncode != 0:
        pytest.skip("mounting a size-limited tmpfs needs root with mount rights")
    yield folder
    import gc

    gc.collect()  # stores still mapping files there keep the mount busy
    subprocess.run(["umount", "--lazy", str(folder)], check=True)


def test_a_really_full_disk_raises_oserror_not_sigbus(small_folder):
    from ac2vla_rl.distill.trainer import _save_round

    store = small_folder / "demos"
    DemoStore(store, pixels_shape=(3, 8, 8)).append(_fake_episode(4), task="Lift", capacity_hint=4)
    with pytest.raises(OSError) as info:
        DemoStore(store, pixels_shape=(3, 8, 8)).append(
            _fake_episode(3000), task="Lift", capacity_hint=6000
        )
    assert error_line(info.value).startswith("error: no space left")
    assert DemoStore(store, readonly=True).num_episodes == 1
    frames = TensorDict({"pixels": torch.zeros(4000, 3, 8, 8, dtype=torch.uint8)}, [4000])
    with pytest.raises(OSError, match="no space for .* a stored round"):
        _save_round(frames, small_folder / "rounds" / "round_000")
