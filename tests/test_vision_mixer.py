"""Token mixing in the vision encoder (``VLAConfig.vision_mixer``) and the uniform
stochastic-depth schedule: the second routable-teacher recipe (issue 31)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config
from torch.utils.flop_counter import FlopCounterMode

from ac2vla_rl.bc import BCOptions, grow_vision_mixer, train_bc
from ac2vla_rl.models import DenseVLA, VLAConfig, vision_flops
from ac2vla_rl.models import vla as vla_module
from ac2vla_rl.models.vla import content_token_mask, random_token_mask, stochastic_depth_mask
from ac2vla_rl.policy.dense import DenseVLAPolicy
from ac2vla_rl.policy.routed import config_fingerprint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bc_data import CFG, demos  # noqa: E402
from test_routable_bc import loss_arguments_seen  # noqa: E402
from test_token_drop import _batch  # noqa: E402

SMALL = tiny_vla_config()


def _pixels(n: int = 2, size: int = 84) -> torch.Tensor:
    return torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8)


def test_a_grown_mixer_starts_as_the_identity_and_then_mixes_neighbours():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    grown = grow_vision_mixer(vla, 2, kernel=3)
    px = _pixels()
    assert torch.equal(grown.encode_vision(px), vla.encode_vision(px))
    with torch.no_grad():
        for block in grown.vision.mixer:
            block.proj.weight.normal_(0, 0.1)
    # one changed patch changes its own token and its neighbours' (two 3x3 blocks: 5x5), only
    a, b = px.clone(), px.clone()
    b[0, :, :8, :8] = 255 - b[0, :, :8, :8]  # the patch of token 0 (row 0, column 0)
    diff = (grown.encode_vision(a) - grown.encode_vision(b))[0].abs().sum(-1) > 1e-6
    grid = diff.reshape(10, 10)
    assert grid[:3, :3].all() and not grid[3:, :].any() and not grid[:, 3:].any()
    assert torch.equal(
        (vla.encode_vision(a) - vla.encode_vision(b))[0].abs().sum(-1) > 1e-6,
        torch.arange(100) == 0,
    )


def test_the_mixer_flops_are_counted_as_the_analytic_count():
    vla = DenseVLA(tiny_vla_config(vision_mixer=2, vision_mixer_kernel=5))
    with FlopCounterMode(display=False) as counter:
        vla.encode_vision(_pixels(1))
    assert counter.get_total_flops() == vision_flops(vla.config)
    assert vision_flops(vla.config) > vision_flops(SMALL)


def test_the_compiled_vision_form_equals_the_convolution_with_a_mixer():
    torch.manual_seed(0)
    vla = DenseVLA(tiny_vla_config(vision_mixer=1), embed_text=False).double()
    for block in vla.vision.mixer:
        torch.nn.init.normal_(block.proj.weight, 0, 0.1)
    px = _pixels()
    assert torch.allclose(vla.vision.forward_matmul(px), vla.vision(px), atol=1e-12)


def test_mixer_free_configs_keep_their_fingerprint_and_a_mixer_changes_it():
    plain = VLAConfig()
    assert "vision_mixer" not in plain.identity_dict()
    assert config_fingerprint(plain) != config_fingerprint(VLAConfig(vision_mixer=2))
    assert VLAConfig.from_dict(plain.identity_dict()) == plain  # old checkpoints load


@pytest.mark.parametrize(
    ("fields", "message"),
    [({"vision_mixer": -1}, "vision_mixer must be >= 0"), ({"vision_mixer_kernel": 4}, "odd")],
)
def test_bad_mixer_settings_are_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        VLAConfig(**fields)


def test_a_warm_start_may_grow_the_mixer_and_nothing_else(tmp_path):
    warm = train_bc(CFG, demos(), BCOptions(steps=1, progress=False)).model
    path = tmp_path / "warm.pt"
    DenseVLAPolicy(warm).save_checkpoint(path)
    grown_cfg = VLAConfig.from_dict({**CFG.to_dict(), "vision_mixer": 1, "vision_mixer_kernel": 3})
    opts = BCOptions(steps=0, progress=False, init_from=str(path))
    model = train_bc(grown_cfg, demos(), opts).model
    assert model.config == grown_cfg
    px = _pixels(2, 16)
    assert torch.equal(model.encode_vision(px), warm.encode_vision(px))
    wider = VLAConfig.from_dict({**CFG.to_dict(), "vision_mixer": 1, "d_model": 32})
    with pytest.raises(ValueError, match="differs from the one given in more than vision_mixer"):
        train_bc(wider, demos(), opts)


def test_uniform_stochastic_depth_skips_every_block_at_layer_drop():
    m = stochastic_depth_mask(20_000, 4, 0.3, torch.Generator().manual_seed(0), "uniform")
    skip = 1 - m.float().mean(0)
    torch.testing.assert_close(skip, torch.full((4,), 0.3), atol=0.015, rtol=0)
    both = (~m[:, 0] & ~m[:, 1]).float().mean()  # independent: any pair is trained skipped
    assert abs(float(both) - 0.09) < 0.01
    with pytest.raises(ValueError, match="must be one of linear, uniform"):
        stochastic_depth_mask(4, 4, 0.3, schedule="cubic")


def test_train_bc_passes_the_layer_drop_schedule(monkeypatch):
    opts = BCOptions(steps=1, progress=False, layer_drop=0.2, layer_drop_schedule="uniform")
    assert loss_arguments_seen(monkeypatch, opts, "layer_drop_schedule") == ["uniform"]
    with pytest.raises(ValueError, match="layer_drop_schedule must be one of linear, uniform"):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, layer_drop_schedule="x"))


def test_content_masks_keep_tokens_clumped_by_appearance_and_random_ones_are_unchanged():
    torch.manual_seed(0)
    # two appearances: tokens 0-49 bright, 50-99 dark; a content mask keeps one kind mostly
    V = torch.cat([torch.ones(1, 50, 8), -torch.ones(1, 50, 8)], 1) + 0.01 * torch.randn(1, 100, 8)
    m = content_token_mask(V.expand(64, -1, -1), 0.4, torch.Generator().manual_seed(0))
    assert m.sum(-1).eq(40).all()
    same_side = torch.maximum(m[:, :50].sum(-1), m[:, 50:].sum(-1))
    assert same_side.eq(40).all()
    u = random_token_mask(64, 100, 0.4, torch.Generator().manual_seed(0))
    assert torch.maximum(u[:, :50].sum(-1), u[:, 50:].sum(-1)).float().mean() < 30


@pytest.mark.parametrize("kinds", ["content", "mixed"])
def test_train_bc_draws_the_token_masks_asked_for(monkeypatch, kinds):
    seen = []
    real = vla_module.content_token_mask

    def spy(V, keep, generator=None):
        seen.append(V.shape[0])
        return real(V, keep, generator)

    monkeypatch.setattr(vla_module, "content_token_mask", spy)
    opts = BCOptions(steps=1, progress=False, token_drop=1.0, token_masks=kinds)
    train_bc(CFG, demos(), opts)
    assert seen and seen[0] > 0
    with pytest.raises(ValueError, match="token_masks must be one of random, content, mixed"):
        train_bc(CFG, demos(), BCOptions(steps=1, progress=False, token_masks="clumps"))


def test_random_token_masks_are_todays_loss_bit_for_bit():
    torch.manual_seed(0)
    vla = DenseVLA(SMALL)
    batch = _batch()
    kw = dict(token_drop=0.5, token_keep=(0.3, 0.9))
    a = vla.loss(batch, torch.Generator().manual_seed(3), **kw)
    b = vla.loss(batch, torch.Generator().manual_seed(3), token_masks="random", **kw)
    assert torch.equal(a, b)
