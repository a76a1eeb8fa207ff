"""Behaviour cloning's weight average (``--ema-decay``): what it averages, what it returns, resume."""

from __future__ import annotations

import warnings

import pytest
import torch
from _bc_data import CFG, demos

import ac2vla_rl.bc as bc
from ac2vla_rl.bc import BCDataset, BCOptions, train_bc, weight_average
from ac2vla_rl.policy import DenseVLAPolicy


def _opts(path=None, **kw) -> BCOptions:
    base = dict(
        steps=4,
        batch_size=6,
        lr=1e-2,
        warmup_steps=1,
        checkpoint_path=path,
        checkpoint_every=2,
        log_every=1,
        progress=False,
        ema_decay=0.5,
    )
    return BCOptions(**{**base, **kw})


def _data() -> BCDataset:
    return BCDataset.from_source(demos(), chunk_len=CFG.chunk_len)


def test_the_result_is_the_average_of_the_trained_weights_step_by_step(tmp_path, monkeypatch):
    trained_model, seen = [], []
    real_average, real_step = bc.weight_average, torch.optim.AdamW.step

    def keep_model(model, decay):
        trained_model.append(model)
        return real_average(model, decay)

    def record(self, *a, **kw):  # the trained weights after every step
        out = real_step(self, *a, **kw)
        seen.append({n: p.detach().clone() for n, p in trained_model[0].named_parameters()})
        return out

    monkeypatch.setattr(bc, "weight_average", keep_model)
    monkeypatch.setattr(torch.optim.AdamW, "step", record)
    res = train_bc(CFG, _data(), _opts(str(tmp_path / "t.pt")))
    assert len(seen) == 4
    avg = seen[0]  # the first update copies, then avg <- 0.5 avg + 0.5 w
    for weights in seen[1:]:
        avg = {n: 0.5 * avg[n] + 0.5 * w for n, w in weights.items()}
    named = dict(res.model.named_parameters())
    assert named.keys() == avg.keys()
    for name, a in avg.items():
        torch.testing.assert_close(named[name].detach(), a)
    # the trainer checkpoint keeps the trained weights, which differ from the average
    trained = torch.load(tmp_path / "t.pt", weights_only=True)["state_dict"]
    first = next(iter(avg))
    torch.testing.assert_close(trained[first], seen[-1][first])
    assert not torch.equal(trained[first], named[first].detach())


def test_ema_off_returns_the_trained_weights_and_stores_no_average(tmp_path):
    res = train_bc(CFG, _data(), _opts(str(tmp_path / "t.pt"), ema_decay=0.0))
    saved = torch.load(tmp_path / "t.pt", weights_only=True)
    assert "ema" not in saved["trainer"]
    sd = res.model.state_dict()
    assert all(torch.equal(saved["state_dict"][k], sd[k]) for k in sd)


def test_an_interrupted_run_with_the_average_resumes_to_the_same_average(tmp_path, monkeypatch):
    straight = train_bc(CFG, _data(), _opts(str(tmp_path / "straight.pt")))

    class Interrupt(Exception):
        pass

    real_save = bc._save

    def save_then_stop(*args):
        real_save(*args)
        raise Interrupt

    path = str(tmp_path / "resumed.pt")
    monkeypatch.setattr(bc, "_save", save_then_stop)
    with pytest.raises(Interrupt):
        train_bc(CFG, _data(), _opts(path))
    monkeypatch.setattr(bc, "_save", real_save)
    assert torch.load(path, weights_only=True)["trainer"]["ema"]["n_averaged"] == 2
    torch.manual_seed(999)
    resumed = train_bc(CFG, _data(), _opts(path))
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the trainer checkpoint loads as a policy: the trained weights
    DenseVLAPolicy.from_checkpoint(path)


def test_bad_ema_decays_are_refused_and_a_changed_decay_does_not_resume(tmp_path):
    for bad in (1.0, -0.1, 2.0):
        with pytest.raises(ValueError, match=r"ema_decay must be in \[0, 1\)"):
            train_bc(CFG, _data(), _opts(None, ema_decay=bad))
    train_bc(CFG, _data(), _opts(str(tmp_path / "run.pt")))
    with pytest.raises(ValueError, match="ema_decay"):
        train_bc(CFG, _data(), _opts(str(tmp_path / "run.pt"), ema_decay=0.9))


def test_weight_average_is_the_exponential_moving_average():
    lin = torch.nn.Linear(2, 1, bias=False)
    avg = weight_average(lin, 0.9)
    values = [1.0, 3.0, -2.0]
    expect = None
    with torch.no_grad():
        for v in values:
            lin.weight.fill_(v)
            avg.update_parameters(lin)
            expect = v if expect is None else 0.9 * expect + 0.1 * v
    torch.testing.assert_close(avg.module.weight, torch.full((1, 2), expect))


def test_amp_on_a_cpu_without_native_bfloat16_warns_and_is_silent_otherwise(monkeypatch):
    monkeypatch.setattr(bc, "cpu_has_native_bfloat16", lambda: False)
    with pytest.warns(UserWarning, match="without native bfloat16"):
        bc.check_amp(True, "cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bc.check_amp(False, "cpu")  # autocast off
        bc.check_amp(True, "cuda")  # not a CPU
        monkeypatch.setattr(bc, "cpu_has_native_bfloat16", lambda: True)
        bc.check_amp(True, "cpu")  # native bfloat16
