"""Token-drop training of the dense teacher: some samples of a batch see only a random subset
of their vision tokens, run through the same compacted path as a routed policy's pruned step."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config

from ac2vla_rl.bc import BCOptions, train_bc
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.vla import random_token_mask

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_pretrain import CFG, demos  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
import pretrain  # noqa: E402

SMALL = tiny_vla_config(n_layers=2)


def _batch(n: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "pixels": torch.randint(0, 256, (n, 3, 84, 84), dtype=torch.uint8, generator=g),
        "proprio": torch.randn(n, 9, generator=g),
        "task_id": torch.randint(0, 4, (n, 1), generator=g),
        "action_chunk": torch.randn(n, 16, 7, generator=g).clamp(-1, 1),
    }


def _inputs(vla: DenseVLA, b: dict[str, torch.Tensor]):
    V = vla.encode_vision(b["pixels"])
    E, mask = vla.embed_text(b["task_id"])
    return V, E, mask, b["proprio"]


@pytest.mark.parametrize("cells", [False, True])
def test_compacted_z_with_every_token_kept_equals_the_dense_backbone(cells):
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    V, E, mask, proprio = _inputs(vla, _batch(3))
    keep = torch.ones(3, SMALL.n_vision, dtype=torch.bool)
    with torch.no_grad():
        z, n_tok = vla.compacted_z(V, E, mask, proprio, keep, cells=cells)
        dense = vla.backbone_forward(V, E, mask, proprio)
    torch.testing.assert_close(z, dense, rtol=1e-5, atol=1e-5)
    assert bool((n_tok >= SMALL.n_vision).all())


def test_routed_pruned_step_and_token_drop_run_the_same_compacted_sequence():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL).eval()
    V, E, mask, proprio = _inputs(vla, _batch(2))
    keep = random_token_mask(2, SMALL.n_vision, 0.4, torch.Generator().manual_seed(1))
    routed = RoutedVLA(vla, keep_ratio=0.4, token_weighting="cells")
    with torch.no_grad():
        z_routed, n_routed = routed.backbone_z(V, E, mask, proprio, keep, None)
        z_drop, n_drop = vla.compacted_z(V, E, mask, proprio, keep, cells=True)
        z_dense = vla.backbone_forward(V, E, mask, proprio)
    assert torch.equal(z_routed, z_drop) and torch.equal(n_routed, n_drop)
    assert not torch.allclose(z_drop, z_dense, atol=1e-3)  # 60 tokens really are gone


def test_random_token_mask_keeps_the_share_and_is_seeded():
    a = random_token_mask(4, 100, 0.4, torch.Generator().manual_seed(0))
    b = random_token_mask(4, 100, 0.4, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.sum(-1).tolist() == [40] * 4
    assert len({tuple(r.nonzero().reshape(-1).tolist()) for r in a}) == 4


def test_token_drop_samples_see_only_a_kept_share_in_the_range(monkeypatch):
    vla = DenseVLA(SMALL)
    seen = []
    original = DenseVLA.compacted_z

    def recording(self, V, E, mask, proprio, token_mask, *args, **kwargs):
        seen.append((V.shape[0], token_mask.clone(), kwargs.get("cells")))
        return original(self, V, E, mask, proprio, token_mask, *args, **kwargs)

    monkeypatch.setattr(DenseVLA, "compacted_z", recording)
    for seed in range(6):
        loss = vla.loss(
            _batch(8), torch.Generator().manual_seed(seed), token_drop=0.5, token_keep=(0.3, 0.6)
        )
        assert loss.isfinite()
    assert [n for n, _, _ in seen] == [4] * 6 and all(c for _, _, c in seen)
    counts = [int(m.sum(-1)[0]) for _, m, _ in seen]
    assert all(30 <= c <= 60 for c in counts) and len(set(counts)) > 1  # drawn per call
    assert all(bool((m.sum(-1) == m.sum(-1)[0]).all()) for _, m, _ in seen)


def test_token_drop_zero_draws_nothing_and_is_the_plain_loss(monkeypatch):
    vla = DenseVLA(SMALL)
    plain = vla.loss(_batch(), torch.Generator().manual_seed(3))
    monkeypatch.setattr(DenseVLA, "compacted_z", lambda *a, **k: pytest.fail("compacted"))
    off = vla.loss(_batch(), torch.Generator().manual_seed(3), token_drop=0.0)
    assert torch.equal(plain, off)


def test_token_drop_gradients_reach_the_teacher_through_the_compacted_path():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    with torch.no_grad():  # adaLN-zero: at init z gets no gradient; un-zero the head
        for p in vla.head.parameters():
            if not p.any():
                p.normal_(0, 0.05)
    loss = vla.loss(_batch(4), torch.Generator().manual_seed(0), token_drop=1.0)
    loss.backward()
    for name in ("vision.patch.weight", "backbone.blocks.0.attn.qkv.weight", "cognition"):
        grad = dict(vla.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


@pytest.mark.parametrize(
    "options, message",
    [
        ({"token_drop": 1.5}, "token_drop must be in \\[0, 1\\], got 1.5"),
        ({"token_drop": 0.5, "token_keep": [0.9, 0.3]}, "token_keep must be two shares"),
        ({"token_drop": 0.5, "token_keep": [0.0, 0.5]}, "0 < low <= high <= 1"),
        ({"token_drop": 0.5, "token_keep": [0.5]}, "got \\[0.5\\]"),
    ],
)
def test_bad_token_drop_options_are_refused_before_training(options, message):
    with pytest.raises(ValueError, match=message):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, **options))


def test_pretrain_flags_set_token_drop():
    args = pretrain.parse_args(["--token-drop", "0.5", "--token-keep", "0.3", "0.6"])
    assert args.bc.token_drop == 0.5 and args.bc.token_keep == [0.3, 0.6]
    assert pretrain.parse_args([]).bc.token_drop == 0.0
