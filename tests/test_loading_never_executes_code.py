"""Loading never executes code: every loading path refuses a planted pickle payload.

The payload is an object whose unpickling creates a marker folder (``os.mkdir``). Each test first
shows the planted file is live (a plain ``torch.load(weights_only=False)`` or
``TensorDict.load_memmap`` runs it), then that the project's loader refuses the same file with a
``ValueError`` and the marker never appears. Paths covered: the teacher and router checkpoints,
the behaviour-cloning and distillation trainers' resumable state, the distillation trainer's stored
rounds, the demo store, and stored rollouts for the viewer (folders and ``.pt`` files).
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from ac2vla_rl.demos import DemoStore, load_demos
from ac2vla_rl.models.checkpoint import KINDS, load_checkpoint
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.policy.dense import load_dense_vla
from ac2vla_rl.policy.routed import load_router
from ac2vla_rl.viz.record import load_rollout
from tests.test_demos import _fake_episode
from tests.test_distill import _tiny_run_options, tiny_teacher

pytestmark = pytest.mark.reliability


class _Payload:
    """Unpickling this calls ``os.mkdir(marker)``: code run by a loader."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _live(loader, marker: Path) -> None:
    """The plant works: an unsafe loader runs it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            loader()
        except Exception:  # noqa: BLE001 - the payload returns None, so rebuilding may fail
            pass
    assert marker.exists(), "the planted payload did not run under an unsafe loader"
    marker.rmdir()


def _refused(loader, marker: Path, match: str = "pickle|weights_only|not a readable") -> None:
    with pytest.raises(ValueError, match=match):
        loader()
    assert not marker.exists(), "a project loader executed the planted payload"


def _plant_checkpoint(path: Path, kind: str, marker: Path) -> None:
    fmt, version, required = KINDS[kind]
    data = {"format": fmt, "version": version, "config": {}, "state_dict": {}, "metadata": {}}
    data.update({k: {} for k in required if k != "metadata"})
    data["metadata"] = {"note": _Payload(marker)}
    torch.save(data, path)


def _plant_folder(folder: Path, marker: Path) -> None:
    """Rewrite a memmapped TensorDict folder with one extra non-tensor entry that TensorDict
    pickles (into ``<entry>/other.pickle``)."""
    td = TensorDict.load_memmap(folder, allow_pickle=False).clone()
    td.set_non_tensor("note", _Payload(marker))
    shutil.rmtree(folder)
    td.memmap(folder)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_checkpoint_kind_refuses_a_pickle_payload(tmp_path, kind):
    path, marker = tmp_path / f"{kind}.pt", tmp_path / "ran"
    _plant_checkpoint(path, kind, marker)
    _live(lambda: torch.load(path, weights_only=False), marker)
    _refused(lambda: load_checkpoint(path, kind), marker)


def test_teacher_and_router_loaders_refuse_a_pickle_payload(tmp_path):
    marker = tmp_path / "ran"
    teacher, router = tmp_path / "teacher.pt", tmp_path / "router.pt"
    _plant_checkpoint(teacher, "teacher", marker)
    _plant_checkpoint(router, "router", marker)
    _refused(lambda: load_dense_vla(teacher), marker)
    _refused(lambda: DenseVLAPolicy.from_checkpoint(teacher), marker)
    good_teacher = tmp_path / "good_teacher.pt"
    vla = tiny_teacher()
    DenseVLAPolicy(vla).save_checkpoint(good_teacher)
    _refused(lambda: load_router(router, vla.config), marker)
    _refused(lambda: RoutedVLAPolicy.from_checkpoint(good_teacher, router), marker)


def test_bc_trainer_resume_refuses_a_pickle_payload(tmp_path):
    from ac2vla_rl.bc import BCOptions, train_bc

    marker, ckpt = tmp_path / "ran", tmp_path / "bc_trainer.pt"
    _plant_checkpoint(ckpt, "bc_trainer", marker)
    opts = BCOptions(steps=1, checkpoint_path=str(ckpt), progress=False)
    _refused(lambda: train_bc(tiny_teacher().config, _fake_episode(4), opts), marker)


def test_distill_resume_refuses_a_pickled_trainer_state_and_a_pickled_round(tmp_path):
    from ac2vla_rl.distill.trainer import distill

    marker = tmp_path / "ran"
    opts = _tiny_run_options(tmp_path, "state")
    Path(opts.out).mkdir(parents=True)
    _plant_checkpoint(Path(opts.out) / "trainer.pt", "distill_trainer", marker)
    _refused(lambda: distill(opts), marker)

    opts = _tiny_run_options(tmp_path, "round")
    round0 = Path(opts.out) / "rounds" / "round_000"
    TensorDict({"x": torch.zeros(2)}, [2]).memmap(round0)
    _plant_folder(round0, marker)
    _live(lambda: TensorDict.load_memmap(round0), marker)
    _refused(lambda: distill(opts), marker)


def test_demo_store_refuses_a_pickle_payload(tmp_path):
    marker = tmp_path / "ran"
    store = DemoStore(tmp_path / "demos", pixels_shape=(3, 8, 8))
    store.append(_fake_episode(5), task="Lift")
    storage = tmp_path / "demos" / store.meta["storage_dir"]
    _plant_folder(storage, marker)
    _live(lambda: TensorDict.load_memmap(storage), marker)
    _refused(lambda: DemoStore(tmp_path / "demos", readonly=True), marker)
    _refused(lambda: DemoStore(tmp_path / "demos", pixels_shape=(3, 8, 8)), marker)
    _refused(lambda: load_demos(tmp_path / "demos", batch_size=2), marker)


def test_stored_rollouts_refuse_a_pickle_payload(tmp_path):
    marker = tmp_path / "ran"
    rollout = TensorDict({"action": torch.zeros(3, 7)}, [3])
    folder = tmp_path / "rollout"
    rollout.memmap(folder)
    _plant_folder(folder, marker)
    _live(lambda: TensorDict.load_memmap(folder), marker)
    _refused(lambda: load_rollout(folder), marker)
    _refused(lambda: load_rollout(tmp_path), marker)  # a folder of rollout folders

    path = tmp_path / "rollout.pt"
    evil = rollout.clone()
    evil.set_non_tensor("note", _Payload(marker))
    torch.save(evil, path)
    _live(lambda: torch.load(path, weights_only=False), marker)
    _refused(lambda: load_rollout(path), marker)


def test_clean_stored_rollouts_still_load_from_folders_and_files(tmp_path):
    rollout = TensorDict({"action": torch.arange(6.0).reshape(3, 2)}, [3])
    rollout.memmap(tmp_path / "a")
    torch.save(rollout, tmp_path / "b.pt")
    for path in (tmp_path / "a", tmp_path / "b.pt"):
        assert torch.equal(load_rollout(path)["rollout"]["action"], rollout["action"])
    with pytest.raises(ValueError, match="holds a dict, not a TensorDict"):
        torch.save({"action": torch.zeros(1)}, tmp_path / "c.pt")
        load_rollout(tmp_path / "c.pt")
