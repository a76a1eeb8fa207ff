"""Proprio dropout and noise in behaviour cloning (``BCOptions.proprio_drop``/``proprio_noise``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from ac2vla_rl import bc
from ac2vla_rl.bc import BCDataset, BCOptions, perturb_proprio, train_bc
from ac2vla_rl.models import DenseVLA

sys.path.insert(0, str(Path(__file__).parent))
from _bc_data import CFG, demos  # noqa: E402

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
import pretrain  # noqa: E402


def _proprio_seen_by_the_loss(monkeypatch, opts: BCOptions) -> list[torch.Tensor]:
    seen = []
    real = DenseVLA.loss

    def spy(self, batch, *args, **kwargs):
        seen.append(batch["proprio"].clone())
        return real(self, batch, *args, **kwargs)

    monkeypatch.setattr(DenseVLA, "loss", spy)
    train_bc(CFG, demos(), opts)
    return seen


def test_off_draws_nothing_and_returns_the_same_tensor():
    p = torch.randn(5, 9)
    g = torch.Generator().manual_seed(1)
    before = g.get_state()
    assert perturb_proprio(p, torch.zeros(9), torch.ones(9), generator=g) is p
    assert torch.equal(g.get_state(), before)


def test_dropped_samples_get_the_mean_and_the_others_noise_scaled_by_std():
    p = torch.full((2000, 3), 5.0)
    mean, std = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.1, 1.0, 10.0])
    g = torch.Generator().manual_seed(0)
    out = perturb_proprio(p, mean, std, drop=0.25, noise=0.5, generator=g)
    dropped = (out == mean).all(1)
    assert 0.2 < dropped.float().mean().item() < 0.3
    kept = out[~dropped] - 5.0
    assert torch.allclose(kept.std(0), 0.5 * std, rtol=0.1)
    assert torch.allclose(kept.mean(0), torch.zeros(3), atol=0.1 * std.max().item())


def test_both_off_trains_exactly_as_without_the_perturbation(monkeypatch):
    opts = BCOptions(steps=2, batch_size=4, progress=False)
    off = train_bc(CFG, demos(), opts)
    with monkeypatch.context() as m:  # the recipe before the option existed
        m.setattr(bc, "perturb_proprio", lambda proprio, *a, **k: proprio)
        before = train_bc(CFG, demos(), opts)
    for a, b in zip(
        off.model.state_dict().values(), before.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    noisy = train_bc(CFG, demos(), BCOptions(**{**opts.to_dict(), "proprio_noise": 0.5}))
    assert any(
        not torch.equal(a, b)
        for a, b in zip(
            noisy.model.state_dict().values(), off.model.state_dict().values(), strict=True
        )
    )


def test_train_bc_feeds_the_loss_the_perturbed_proprio(monkeypatch):
    opts = BCOptions(steps=3, batch_size=8, progress=False, proprio_drop=1.0)
    seen = _proprio_seen_by_the_loss(monkeypatch, opts)
    model = DenseVLA(CFG)
    model.set_proprio_stats(*BCDataset.from_source(demos(), CFG.chunk_len).proprio_stats())
    for s in seen:  # every sample replaced by the data's mean proprio
        assert torch.allclose(s, model.proprio_mean.expand_as(s))


@pytest.mark.parametrize(
    "options",
    [{"proprio_drop": 1.5}, {"proprio_drop": -0.1}, {"proprio_noise": -1.0}],
)
def test_bad_proprio_options_are_refused_before_training(options):
    with pytest.raises(ValueError, match="proprio_drop must be in \\[0, 1\\]"):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, **options))


def test_pretrain_flags_set_the_proprio_perturbation():
    args = pretrain.parse_args(["--proprio-drop", "0.5", "--proprio-noise", "0.2"])
    assert args.bc.proprio_drop == 0.5 and args.bc.proprio_noise == 0.2
    default = pretrain.parse_args([]).bc
    assert default.proprio_drop == 0.0 and default.proprio_noise == 0.0
