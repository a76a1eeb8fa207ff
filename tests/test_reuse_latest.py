"""Reuse that the gate decides (``RoutingConfig.reuse="latest"``): the last plan, executed while
the reuse gate asks for it and it is younger than ``cache_max_age``; the plan cue (its age and
the scene's change since); its distillation labels."""

from __future__ import annotations

import pytest
import torch
from _tiny import tiny_vla_config
from tensordict import TensorDict

from ac2vla_rl.distill.gather import CACHE_AVAILABLE, CHUNK_CACHED, CUE, Z_CACHED, Z_TEACHER
from ac2vla_rl.distill.trainer import DistillOptions, make_student, train_step
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models.action_head import shift_chunk
from ac2vla_rl.models.cache import (
    CacheState,
    hash_projection,
    latest_lookup,
    scene_change,
    splitmix64,
    vision_code,
    vision_hash,
)
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig, plan_cue
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy

LATEST = dict(mode="cache", reuse="latest", hit_chunk="stored", cache_slots=1)


def _teacher(image_size: int = 32) -> DenseVLA:
    torch.manual_seed(0)
    teacher = DenseVLA(tiny_vla_config(image_size=image_size)).eval()
    with torch.no_grad():  # a non-zero head, so that chunks depend on z
        for p in teacher.head.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return teacher


def _routed(teacher: DenseVLA, **routing) -> RoutedVLA:
    rc = RouterConfig(hidden=16, plan_cue=True)
    torch.manual_seed(1)
    return RoutedVLA(
        teacher, ActionPriorRouter(teacher.config, rc), RoutingConfig(**routing), router_config=rc
    )


def _episode(routed: RoutedVLA, pixels: list[torch.Tensor], seed: int = 0):
    """Steps of one env over the frames ``pixels``; each step's output."""
    cfg = routed.config
    cache = CacheState.empty(
        1, slots=routed.cache_slots, dim=cfg.d_model, chunk_shape=cfg.chunk_shape
    )
    gen = torch.Generator().manual_seed(seed)
    outs = []
    for i, px in enumerate(pixels):
        out = routed.step(
            px,
            torch.zeros(1, 9),
            torch.tensor([[0]]),
            prev_action=torch.zeros(1, 7),
            delta_norm=torch.zeros(1, 1),
            step_count=torch.tensor([[float(i)]]),
            cache=cache,
            generator=gen,
        )
        cache = out.cache
        outs.append(out)
    return outs


def test_the_hash_is_the_hashed_vision_code_bit_for_bit():
    proj = hash_projection(32, 16)
    v = torch.randn(6, 32)
    assert torch.equal(vision_hash(v, proj), splitmix64(vision_code(v, proj)))


def test_scene_change_counts_the_changed_code_bits():
    a = torch.tensor([0b1111_0000, 0b1010])
    assert scene_change(a, a, bits=8).tolist() == [0.0, 0.0]
    assert scene_change(a, torch.tensor([0b0000_0000, 0b0101]), bits=8).tolist() == [0.5, 0.5]


def test_latest_lookup_finds_the_newest_valid_plan_and_none_in_an_empty_cache():
    z = torch.arange(6.0).reshape(1, 3, 2).expand(2, 3, 2)
    valid = torch.tensor([[True, True, False], [False, False, False]])
    age = torch.tensor([[4, 2, 0], [0, 0, 0]])
    hit, z_hit, slot = latest_lookup(z, valid, age)
    assert hit.tolist() == [True, False] and slot.tolist() == [1, -1]
    assert z_hit.tolist() == [[2.0, 3.0], [0.0, 0.0]]


def test_with_the_gate_always_asking_the_last_plan_runs_until_its_age_limit():
    teacher = _teacher()
    # a plan serves the 2 steps after it (cache_max_age 2): re-plan every 3 steps
    routed = _routed(teacher, tau_cache=0.0, cache_max_age=2, **LATEST)
    px = torch.randint(
        0, 256, (1, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    outs = _episode(routed, [px] * 7)
    assert [bool(o.hit) for o in outs] == [False, True, True, False, True, True, False]
    # a reuse executes the stored plan advanced by its age, and runs nothing
    plan = outs[0].chunk
    for lag in (1, 2):
        torch.testing.assert_close(outs[lag].chunk, shift_chunk(plan, torch.tensor([lag])))
        assert float(outs[lag].flops) < 0.1 * float(outs[0].flops)
        assert not outs[lag].layer_mask.any() and not outs[lag].token_mask.any()
    # every plan is stored, requested or not: step 3's plan is the one steps 4 and 5 execute
    torch.testing.assert_close(outs[4].chunk, shift_chunk(outs[3].chunk, torch.tensor([1])))


def test_with_the_gate_never_asking_every_step_plans_as_the_dense_teacher():
    teacher = _teacher()
    routed = _routed(teacher, tau_cache=1.0, cache_max_age=3, **LATEST)
    px = torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8)
    outs = _episode(routed, [px] * 4)
    assert not any(bool(o.hit) for o in outs)
    z = teacher.forward_z(px, torch.zeros(1, 9), torch.tensor([[0]]))
    torch.testing.assert_close(outs[2].z, z)


def test_the_plan_cue_tells_the_router_the_plans_age_and_the_scenes_change():
    teacher = _teacher()
    routed = _routed(teacher, tau_cache=0.0, cache_max_age=8, **LATEST)
    g = torch.Generator().manual_seed(0)
    same = torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8, generator=g)
    other = 255 - same
    outs = _episode(routed, [same, same, same, other])
    L = teacher.config.chunk_len
    cues = [o.cue[0, -(L + 2) :] for o in outs]
    assert cues[0][: L + 1].sum() == 0 and cues[0][-1] == 1.0  # no plan yet: changed "fully"
    assert cues[1][1] == 1.0 and cues[2][2] == 1.0  # ages 1 and 2, one-hot
    assert cues[1][-1] == 0.0 and cues[2][-1] == 0.0  # the same frame: no bit changed
    assert cues[3][-1] > 0.2  # another scene: many bits changed
    assert plan_cue(torch.tensor([3]), torch.tensor([True]), torch.tensor([0.5]), 2).tolist() == [
        [0.0, 0.0, 1.0, 0.5]
    ]


def test_latest_reuse_options_are_checked():
    with pytest.raises(ValueError, match="needs hit_chunk 'stored'"):
        RoutingConfig(reuse="latest", cache_max_age=4)
    with pytest.raises(ValueError, match="and a cache_max_age"):
        RoutingConfig(reuse="latest", hit_chunk="stored")
    with pytest.raises(ValueError, match="unknown reuse 'hash'; accepted: key, latest"):
        RoutingConfig(reuse="hash")
    with pytest.raises(ValueError, match="cache_max_age must be in \\[1, 15\\], got 16"):
        _routed(_teacher(), tau_cache=0.0, cache_max_age=16, **LATEST)
    # the default is not written out: routers and resume keys saved before keep their dicts
    assert "reuse" not in RoutingConfig().to_dict()
    assert (
        RoutingConfig.from_dict(RoutingConfig(**LATEST, cache_max_age=4).to_dict()).reuse
        == "latest"
    )


def test_latest_reuse_labels_compare_the_executed_plan_with_the_fresh_chunk(tmp_path):
    teacher = _teacher()
    path = tmp_path / "t.pt"
    DenseVLAPolicy(teacher).save_checkpoint(path)
    routing = RoutingConfig(**LATEST, cache_max_age=8, tau_cache=0.5)
    opts = DistillOptions(
        teacher=str(path), batch_pairs=2, routing=routing, reuse_tolerance=0.05, reuse_actions=4
    )
    policy = make_student(opts)
    cfg = teacher.config
    assert policy.model.router_config.plan_cue
    n, g = 4, torch.Generator().manual_seed(0)
    pairs = TensorDict(
        {
            "pixels": torch.randint(0, 256, (n, 3, 32, 32), generator=g, dtype=torch.uint8),
            "proprio": torch.randn(n, 9, generator=g),
            "task_id": torch.zeros(n, 1, dtype=torch.long),
            "prev_action": torch.zeros(n, 7),
            "step_count": torch.arange(n)[:, None],
            CUE: torch.zeros(n, policy.model.router.cue_dim),
            Z_TEACHER: torch.randn(n, cfg.d_model, generator=g),
            CACHE_AVAILABLE: torch.tensor([[False], [True], [False], [True]]),
            Z_CACHED: torch.zeros(n, cfg.d_model),
            CHUNK_CACHED: torch.full((n, *cfg.chunk_shape), 50.0),  # far from any fresh chunk
        },
        [n],
    ).reshape(2, 2)
    _, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    assert stats["available"] == 1.0 and stats["good_reuse"] == 0.0 and "reuse" in stats
    # a stored plan equal to the teacher's fresh chunk on the judged actions is a good reuse
    with torch.no_grad():
        z = pairs[Z_TEACHER][:, 1]
        noise = torch.randn((2, 2, *cfg.chunk_shape), generator=torch.Generator().manual_seed(0))
        fresh = teacher.head.sample(z, steps=policy.ddim_steps, noise=noise[:, 0])
    stored = pairs[CHUNK_CACHED].clone()
    stored[:, 1, :4] = fresh[:, :4]  # the rest (not judged) stays far
    pairs[CHUNK_CACHED] = stored
    _, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    assert stats["good_reuse"] == 1.0


@pytest.mark.parametrize(
    "routing",
    [
        dict(mode="routed", tau_cache=0.0, cache_max_age=2, reuse="latest", hit_chunk="stored"),
        dict(mode="routed", tau_cache=0.0, num_layers_skipped=1),
        dict(mode="tokens", keep_ratio=0.4),
    ],
    ids=["latest", "key", "tokens"],
)
def test_expected_flops_share_with_hard_gates_is_the_counted_share(routing):
    teacher = _teacher()
    routed = _routed(teacher, **routing)
    px = torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8)
    outs = _episode(routed, [px] * 4)
    dense = DenseVLAPolicy(teacher).step_flops(int(teacher.instruction_lengths(torch.tensor([0]))))
    for o in outs:
        p_reuse = o.hit.float() if "cache" in routed.axes else None
        # a reuse runs no layer: its plan cost (every layer) has weight 0
        layers = o.layer_mask.float() if "layers" in routed.axes and not o.hit.any() else None
        share = routed.expected_flops_share(torch.tensor([[0]]), p_reuse, None, layers)
        torch.testing.assert_close(share, o.flops.reshape(-1).double() / dense)


def test_the_flops_target_holds_the_mean_share_and_reaches_the_reuse_gate():
    from ac2vla_rl.distill.losses import flops_target_loss

    share = torch.tensor([0.1, 0.5], requires_grad=True)
    loss = flops_target_loss(share, 0.2)
    torch.testing.assert_close(loss, torch.tensor(0.01))  # (0.3 - 0.2)^2: the mean, not each
    teacher = _teacher()
    routed = _routed(teacher, tau_cache=0.5, cache_max_age=8, **LATEST)
    p = torch.tensor([[0.2], [0.9]], requires_grad=True)
    share = routed.expected_flops_share(torch.tensor([[0], [0]]), p, None, None)
    assert share[1] < share[0]  # reusing is cheaper
    flops_target_loss(share, 0.05).backward()
    assert (p.grad < 0).all()  # below the target only by reusing more
