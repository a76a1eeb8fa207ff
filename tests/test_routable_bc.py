"""Routability regularisers of behaviour cloning: stochastic depth (a sample skips blocks through
their residual stream) and per-sample token dropout (a sample sees a random subset of its
vision tokens), both through the paths a routed step takes at inference."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config

from ac2vla_rl.bc import BCOptions, train_bc
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models import vla as vla_module
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.vla import random_token_mask, stochastic_depth_mask

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bc_data import CFG, demos  # noqa: E402
from test_token_drop import _batch, _inputs  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
import pretrain  # noqa: E402

SMALL = tiny_vla_config()


def _z_of_loss(vla: DenseVLA, batch, monkeypatch, **kw) -> torch.Tensor:
    """The cognition features the loss trains the head on."""
    seen = {}

    def capture(z, target, **_):
        seen["z"] = z
        return z.sum()

    monkeypatch.setattr(vla.head, "loss", capture)
    vla.loss(batch, torch.Generator().manual_seed(0), **kw)
    return seen["z"]


def test_both_regularisers_off_is_todays_loss_bit_for_bit(monkeypatch):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    plain = vla.loss(_batch(), torch.Generator().manual_seed(3))
    monkeypatch.setattr(vla_module, "stochastic_depth_mask", lambda *a: pytest.fail("drawn"))
    monkeypatch.setattr(DenseVLA, "compacted_z", lambda *a, **k: pytest.fail("compacted"))
    off = vla.loss(
        _batch(), torch.Generator().manual_seed(3), layer_drop=0.0, token_keep_draw="sample"
    )
    assert torch.equal(plain, off)


def test_a_skipped_block_is_the_identity_on_its_residual_stream(monkeypatch):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    batch = _batch(3)
    mask = torch.tensor([[True, False, True], [True, True, False], [True, True, True]])
    monkeypatch.setattr(vla_module, "stochastic_depth_mask", lambda *a: mask)
    with torch.no_grad():
        z = _z_of_loss(vla, batch, monkeypatch, layer_drop=0.5)
        V, E, text_mask, proprio = _inputs(vla, batch)
        tokens, positions, kpm = vla.assemble(V, E, text_mask, proprio)
        angles = vla.backbone.rope(positions, tokens.dtype)
        for b in range(3):  # each sample alone, its skipped blocks not called at all
            h = tokens[b : b + 1]
            for layer, block in enumerate(vla.backbone.blocks):
                if mask[b, layer]:
                    k = None if kpm is None else kpm[b : b + 1]
                    a = angles if angles.cos.shape[0] == 1 else angles.index(torch.tensor([b]))
                    h = block(h, a, k)
            torch.testing.assert_close(z[b], vla.backbone.ln_f(h[:, -1])[0], rtol=1e-5, atol=1e-5)
        full = vla.backbone_forward(V, E, text_mask, proprio)
    torch.testing.assert_close(z[2], full[2], rtol=1e-5, atol=1e-5)  # nothing skipped
    assert not torch.allclose(z[0], full[0], atol=1e-4)


@pytest.mark.parametrize("weighting", ["cells", "none"])
def test_the_token_dropout_forward_equals_the_compacted_inference_path(monkeypatch, weighting):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    batch = _batch(4)
    token_mask = random_token_mask(4, SMALL.n_vision, torch.tensor([0.3, 0.5, 0.7, 0.9]))
    layer_mask = torch.tensor([[True, True, False]] * 2 + [[True, False, True]] * 2)
    monkeypatch.setattr(vla_module, "random_token_mask", lambda *a: token_mask)
    monkeypatch.setattr(vla_module, "stochastic_depth_mask", lambda *a: layer_mask)
    with torch.no_grad():
        z = _z_of_loss(
            vla,
            batch,
            monkeypatch,
            token_drop=1.0,
            token_keep_draw="sample",
            layer_drop=0.3,
            cells=weighting == "cells",
        )
        routed = RoutedVLA(vla, token_weighting=weighting)
        V, E, text_mask, proprio = _inputs(vla, batch)
        z_routed, n_tok = routed.backbone_z(V, E, text_mask, proprio, token_mask, layer_mask)
    torch.testing.assert_close(z, z_routed, rtol=1e-5, atol=1e-5)
    assert len(set(n_tok.tolist())) == 4  # a different count per sample


def test_token_keep_per_sample_draws_a_share_per_sample_in_the_range(monkeypatch):
    vla = DenseVLA(SMALL)
    seen = []
    original = DenseVLA.compacted_z

    def recording(self, V, E, mask, proprio, token_mask, *args, **kwargs):
        seen.append(token_mask.sum(-1))
        return original(self, V, E, mask, proprio, token_mask, *args, **kwargs)

    monkeypatch.setattr(DenseVLA, "compacted_z", recording)
    vla.loss(
        _batch(8),
        torch.Generator().manual_seed(0),
        token_drop=1.0,
        token_keep=(0.3, 0.6),
        token_keep_draw="sample",
    )
    counts = seen[0].tolist()
    assert all(30 <= c <= 60 for c in counts) and len(set(counts)) > 1


def test_the_dense_share_runs_every_block_and_leaves_the_other_samples_draws(monkeypatch):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    batch = _batch(4)
    kw = dict(layer_drop=0.6, layer_drop_schedule="uniform")
    with torch.no_grad():
        full = vla.backbone_forward(*_inputs(vla, batch))
        without = _z_of_loss(vla, batch, monkeypatch, **kw)
        with_share = _z_of_loss(vla, batch, monkeypatch, dense_share=0.5, **kw)
    torch.testing.assert_close(with_share[2:], full[2:], rtol=1e-5, atol=1e-5)
    assert torch.equal(with_share[:2], without[:2])  # the same draws for the regularised half
    assert not torch.allclose(without[2:], full[2:], atol=1e-4)  # they skipped blocks before


def test_train_bc_passes_the_dense_share_and_refuses_one_overlapping_token_drop(monkeypatch):
    opts = BCOptions(steps=1, progress=False, layer_drop=0.2, dense_share=0.25)
    assert loss_arguments_seen(monkeypatch, opts, "dense_share") == [0.25]
    with pytest.raises(ValueError, match="token_drop 0.8 \\+ dense_share 0.3 exceeds"):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, token_drop=0.8, dense_share=0.3))
    assert pretrain.parse_args(["--dense-share", "0.4"]).bc.dense_share == 0.4
    assert pretrain.parse_args([]).bc.dense_share == 0.0


def test_stochastic_depth_rises_linearly_to_layer_drop_at_the_last_block():
    m = stochastic_depth_mask(20_000, 5, 0.4, torch.Generator().manual_seed(0))
    skip = 1 - m.float().mean(0)
    torch.testing.assert_close(skip, torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4]), atol=0.015, rtol=0)
    assert not torch.equal(m[0], m[1]) or not torch.equal(m[1], m[2])  # per sample


def test_layer_drop_gradients_reach_every_block():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    loss = vla.loss(_batch(16), torch.Generator().manual_seed(0), layer_drop=0.5)
    loss.backward()
    assert all(p.grad is not None for p in vla.backbone.parameters() if p.requires_grad)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"layer_drop": 1.0}, "layer_drop must be in \\[0, 1\\)"),
        ({"layer_drop": -0.1}, "layer_drop must be in"),
        ({"token_keep_draw": "batch"}, "token_keep_draw must be one of step, sample"),
        ({"token_weighting": "prop"}, "token_weighting must be cells or none"),
    ],
)
def test_bad_regulariser_options_are_refused_before_training(options, message):
    with pytest.raises(ValueError, match=message):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, **options))


def test_pretrain_flags_set_the_regularisers():
    args = pretrain.parse_args(
        ["--layer-drop", "0.2", "--token-keep-draw", "sample", "--token-weighting", "none"]
    )
    assert args.bc.layer_drop == 0.2 and args.bc.token_keep_draw == "sample"
    assert args.bc.token_weighting == "none"
    default = pretrain.parse_args([]).bc
    assert default.layer_drop == 0.0 and default.token_keep_draw == "step"
    assert default.token_weighting == "cells"  # the first recipe's proportional attention


@pytest.mark.parametrize(("weighting", "cells"), [("cells", True), ("none", False)])
def test_train_bc_runs_token_dropout_with_the_token_weighting_asked_for(
    monkeypatch, weighting, cells
):
    opts = BCOptions(steps=1, progress=False, token_drop=0.5, token_weighting=weighting)
    assert loss_arguments_seen(monkeypatch, opts, "cells") == [cells]


def loss_arguments_seen(monkeypatch, opts: BCOptions, name: str) -> list:
    """The ``name`` keyword :func:`train_bc` passes to ``DenseVLA.loss`` at each step."""
    seen = []
    real = DenseVLA.loss

    def spy(self, batch, *args, **kw):
        seen.append(kw[name])
        return real(self, batch, *args, **kw)

    monkeypatch.setattr(DenseVLA, "loss", spy)
    train_bc(CFG, demos(), opts)
    return seen


def test_feature_match_adds_the_distance_of_the_regularised_features_from_the_dense_ones(
    monkeypatch,
):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    batch = _batch(4)
    kw = dict(token_drop=0.5, token_keep=(0.4, 0.4), layer_drop=0.5, layer_drop_schedule="uniform")
    with torch.no_grad():
        plain = vla.loss(batch, torch.Generator().manual_seed(0), **kw)
        matched = vla.loss(batch, torch.Generator().manual_seed(0), feature_match=2.0, **kw)
        dense = vla.forward_z(batch["pixels"], batch["proprio"], batch["task_id"])
        z = _z_of_loss(vla, batch, monkeypatch, **kw)  # the same draws (seed 0)
    expected = (z - dense).pow(2).sum() / dense.pow(2).sum()
    assert float(expected) > 1e-4  # the regularised features moved
    torch.testing.assert_close(matched - plain, 2.0 * expected, rtol=1e-4, atol=1e-7)


def test_feature_match_without_a_regulariser_runs_no_dense_pass_and_adds_nothing(monkeypatch):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    plain = vla.loss(_batch(), torch.Generator().manual_seed(3))
    calls = []
    real = DenseVLA.forward_z
    monkeypatch.setattr(DenseVLA, "forward_z", lambda self, *a: calls.append(1) or real(self, *a))
    matched = vla.loss(_batch(), torch.Generator().manual_seed(3), feature_match=1.0)
    assert torch.equal(plain, matched) and len(calls) == 1  # the plain pass only


def test_feature_match_changes_the_backbone_gradients():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    batch = _batch(8)
    kw = dict(layer_drop=0.5, layer_drop_schedule="uniform", token_drop=0.5)
    vla.zero_grad()
    vla.loss(batch, torch.Generator().manual_seed(0), feature_match=1.0, **kw).backward()
    with_term = [p.grad.clone() for p in vla.backbone.parameters() if p.grad is not None]
    vla.zero_grad()
    vla.loss(batch, torch.Generator().manual_seed(0), **kw).backward()
    without = [p.grad for p in vla.backbone.parameters() if p.grad is not None]
    assert any(not torch.allclose(a, b) for a, b in zip(with_term, without, strict=True))


def test_train_bc_passes_feature_match_and_refuses_a_negative_weight(monkeypatch):
    opts = BCOptions(steps=1, progress=False, layer_drop=0.2, feature_match=0.5)
    assert loss_arguments_seen(monkeypatch, opts, "feature_match") == [0.5]
    with pytest.raises(ValueError, match="feature_match must be a finite weight >= 0"):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, feature_match=-1.0))
    assert pretrain.parse_args(["--feature-match", "1"]).bc.feature_match == 1.0
    assert pretrain.parse_args([]).bc.feature_match == 0.0
