"""The router and the three ways of saving compute (issue 6 acceptance tests)."""

from __future__ import annotations

import doctest

import pytest
import torch
from _tiny import tiny_vla_config
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from ac2vla_rl.models import Backbone, DenseVLA, VLAConfig
from ac2vla_rl.models.cache import (
    CacheState,
    cache_key,
    cache_lookup,
    cache_update,
    delta_proxy,
    hash_projection,
    vision_hash,
)
from ac2vla_rl.models.compaction import compact, rope_align, soft_token_scale, topk_mask
from ac2vla_rl.models.executor import run_gated_blocks
from ac2vla_rl.models.layer_skip import bin_gate, gated_residual
from ac2vla_rl.models.rope import default_positions
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig, pool_text, pool_vision
from ac2vla_rl.models.routing import METHODS, RoutingConfig, parse_axes
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

CACHE = ("z", "key", "valid", "age", "hits", "requests", "chunk")


def tiny_teacher(seed: int = 0, **kw) -> DenseVLA:
    torch.manual_seed(seed)
    return DenseVLA(tiny_vla_config(**kw)).eval()


def obs(batch: int, seed: int = 0, **extra) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "pixels": torch.randint(0, 256, (batch, 3, 84, 84), generator=g, dtype=torch.uint8),
            "proprio": torch.randn(batch, 9, generator=g),
            "task_id": torch.randint(0, 4, (batch, 1), generator=g),
            "prev_action": torch.rand(batch, 7, generator=g) * 2 - 1,
            "action_delta": (delta := torch.randn(batch, 7, generator=g) * 0.1),
            "action_delta_norm": delta_proxy(delta),
            "step_count": torch.randint(0, 50, (batch, 1), generator=g),
        },
        [batch],
    )
    td.update(extra)
    return td


# -- compaction ---------------------------------------------------------------------------
@pytest.mark.parametrize("ragged", [False, True])
def test_compacted_forward_equals_masked_full_forward_float64(ragged):
    torch.manual_seed(0)
    cfg = VLAConfig(d_model=32, n_heads=4, n_layers=3)
    bb = Backbone(cfg).double().eval()
    b, n_v, n_t = 4, 20, 5
    for trial in range(5):
        V = torch.randn(b, n_v, 32, dtype=torch.float64)
        rest = torch.randn(b, n_t + 2, 32, dtype=torch.float64)
        scores = torch.rand(b, n_v)
        if ragged:
            keep = torch.rand(b, n_v) < 0.4
            keep[:, 3] = True  # at least one token
        else:
            keep = topk_mask(scores, 0.3 + 0.1 * trial)
        packed = compact(V, keep)
        pos = rope_align(packed.index, packed.n_orig, n_t)
        tokens = torch.cat((packed.tokens, rest), 1)
        kpm = None
        if packed.valid is not None:
            kpm = torch.cat((packed.valid, torch.ones(b, n_t + 2, dtype=torch.bool)), 1)
        out_c = bb(tokens, pos, kpm)
        full_kpm = torch.cat((keep, torch.ones(b, n_t + 2, dtype=torch.bool)), 1)
        out_f = bb(torch.cat((V, rest), 1), default_positions(n_v, n_t), full_kpm)
        # the non-vision tokens (text, proprio, cognition) and every kept vision token agree
        torch.testing.assert_close(out_c[:, -(n_t + 2) :], out_f[:, n_v:], atol=1e-5, rtol=0)
        for i in range(b):
            kept = packed.index[i][packed.valid[i]] if packed.valid is not None else packed.index[i]
            n = kept.numel()
            torch.testing.assert_close(out_c[i, :n], out_f[i, kept], atol=1e-5, rtol=0)


def test_compaction_keeps_original_order_positions_and_at_least_one_token():
    V = torch.arange(12.0).reshape(1, 6, 2)
    mask = torch.tensor([[False, True, False, False, True, False]])
    packed = compact(V, mask)
    assert packed.index.tolist() == [[1, 4]] and packed.n_orig == 6
    assert torch.equal(packed.tokens, V[:, [1, 4]])
    assert rope_align(packed.index, 6, n_text=2).tolist() == [[2, 5, 7, 8, 9, 10]]
    assert topk_mask(torch.rand(3, 10), 0.01).sum(-1).tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="at least 1"):
        compact(V, torch.zeros(1, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="keep ratio"):
        topk_mask(torch.rand(1, 4), 1.5)
    with pytest.raises(ValueError, match="bool of shape"):
        compact(V, torch.ones(1, 5, dtype=torch.bool))


def test_soft_token_scale_multiplies_each_token_by_its_score():
    e = torch.ones(2, 3, 4)
    p = torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.0, 0.25]])
    assert torch.equal(soft_token_scale(e, p)[..., 0], p)


# -- layer skipping -----------------------------------------------------------------------
def test_subbatched_layer_skipping_equals_each_sample_alone():
    torch.manual_seed(1)
    cfg = VLAConfig(d_model=32, n_heads=2, n_layers=4)
    bb = Backbone(cfg).double().eval()
    b, s = 6, 9
    h = torch.randn(b, s, 32, dtype=torch.float64)
    pos = torch.arange(s).expand(b, s) + torch.randint(0, 5, (b, 1))
    angles = bb.rope(pos, torch.float64)
    gates = torch.rand(b, 4) < 0.5
    gates[0] = False  # a sample that skips everything
    gates[1] = True
    out = run_gated_blocks(bb.blocks, h, angles, None, gates)
    for i in range(b):
        x = h[i : i + 1]
        a = angles.index(slice(i, i + 1))
        for layer, block in enumerate(bb.blocks):
            if gates[i, layer]:
                x = block(x, a, None)
        torch.testing.assert_close(out[i : i + 1], x, atol=1e-12, rtol=0)
    assert torch.equal(out[0], h[0])


def test_skipped_layers_see_only_active_samples():
    cfg = VLAConfig(d_model=16, n_heads=2, n_layers=2)
    bb = Backbone(cfg).eval()
    seen = []
    bb.blocks[1].register_forward_hook(lambda m, args, out: seen.append(args[0].shape[0]))
    gates = torch.tensor([[True, True], [True, False], [True, False]])
    run_gated_blocks(bb.blocks, torch.randn(3, 5, 16), bb.rope(torch.arange(5)), None, gates)
    assert seen == [1]
    run_gated_blocks(
        bb.blocks, torch.randn(3, 5, 16), bb.rope(torch.arange(5)), None, gates & False
    )
    assert seen == [1]  # a layer no sample runs is never called


def test_bin_gate_threshold_caps_and_forced_budget():
    p = torch.tensor([[0.9, 0.1, 0.2, 0.8], [0.4, 0.3, 0.2, 0.1]])
    assert bin_gate(p).tolist() == [[True, False, False, True], [False] * 4]
    assert bin_gate(p, max_skip=1).sum(-1).tolist() == [3, 3]
    assert bin_gate(p, num_skip=1).tolist() == [
        [True, False, True, True],
        [True, True, True, False],
    ]
    h, f = torch.zeros(2, 3, 4), torch.ones(2, 3, 4)
    assert gated_residual(h, f, torch.tensor([0.25, 1.0]))[:, 0, 0].tolist() == [0.25, 1.0]


# -- router -------------------------------------------------------------------------------
def test_router_heads_shapes_init_and_detached_inputs():
    cfg = tiny_vla_config()
    router = ActionPriorRouter(cfg, RouterConfig(hidden=16))
    V = torch.randn(2, cfg.n_vision, 32, requires_grad=True)
    E = torch.randn(2, 5, 32, requires_grad=True)
    out = router(
        V, E, None, torch.zeros(2, 7), torch.tensor([[0], [9]]), torch.zeros(2, router.cue_dim)
    )
    assert out.p_cache.shape == (2, 1) and out.token_scores.shape == (2, 100)
    assert out.layer_probs.shape == (2, 3) and bool((out.layer_probs > 0.95).all())
    (out.token_scores.sum() + out.layer_probs.sum() + out.p_cache.sum()).backward()
    assert V.grad is None and E.grad is None  # detached: no gradient into the backbone path
    assert router.token_v.weight.grad is not None


def test_router_pools_follow_the_paper():
    V = torch.tensor([[[1.0, 0.0], [3.0, 4.0]]])
    assert pool_vision(V).tolist() == [[2.5, 3.0]]  # (mean + max) / 2
    E = torch.tensor([[[1.0], [3.0], [100.0]]])
    mask = torch.tensor([[True, True, False]])
    assert pool_text(E, mask).tolist() == [[2.5]]  # (last valid 3 + mean 2) / 2


def test_action_context_changes_the_gates_and_visual_only_ignores_it():
    cfg = tiny_vla_config()
    torch.manual_seed(0)
    V, E = torch.randn(1, 100, 32), torch.randn(1, 4, 32)
    for ctx, expect_change in ((True, True), (False, False)):
        router = ActionPriorRouter(cfg, RouterConfig(hidden=16, action_context=ctx))
        cue = torch.zeros(1, router.cue_dim)
        a = router(V, E, None, torch.zeros(1, 7), torch.zeros(1, 1), cue)
        b = router(V, E, None, torch.ones(1, 7), torch.full((1, 1), 7), cue)
        changed = not torch.equal(a.token_scores, b.token_scores)
        assert changed == expect_change


# -- the routed policy ---------------------------------------------------------------------
def test_router_keeping_everything_never_reusing_matches_dense_policy_actions():
    teacher = tiny_teacher()
    dense = DenseVLAPolicy(teacher, seed=3)
    routed = RoutedVLAPolicy(
        teacher, mode="routed", keep_ratio=1.0, tau_cache=1.0, max_layers_skipped=0, seed=3
    )
    td = obs(3)
    cache = CacheState.empty(3, 4, 32)
    for name, value in zip(
        ("z", "key", "valid", "age", "hits", "requests", "chunk"), cache, strict=True
    ):
        td["cache", name] = value
    for step in range(3):
        a = dense(td.clone())
        r = routed(td.clone())
        assert torch.equal(a["action"], r["action"]), step
        assert torch.equal(a["action_chunk"], r["action_chunk"])
        assert not r["route", "cache_request"].any() and r["route", "token_mask"].all()
        assert r["route", "layer_mask"].all()
        # the routed step counts the dense step plus the router and the cache key's hash
        extra = routed.model.router.flops() + 2 * 32 * routed.model.hash_proj.shape[1]
        torch.testing.assert_close(
            r["route", "flops"] - a["route", "flops"],
            torch.full((3, 1), float(extra)),
            rtol=1e-5,
            atol=4.0,
        )


def test_fastv_layer_is_checked_only_for_the_fastv_method():
    shallow = tiny_teacher(n_layers=2)  # the default fastv_layer 2 does not fit two layers
    assert RoutedVLAPolicy(shallow, mode="routed").routing.fastv_layer == 2
    with pytest.raises(ValueError, match="fastv_layer must be in"):
        RoutedVLAPolicy(shallow, mode="tokens", method="fastv-style")


def test_routed_policy_ensembles_like_the_dense_policy():
    teacher = tiny_teacher()
    dense = DenseVLAPolicy(teacher, seed=3, ensemble=True)
    routed = RoutedVLAPolicy(teacher, mode="dense", seed=3, ensemble=True)
    for step in range(3):
        td = obs(2, seed=step)
        td["step_count"] = torch.full((2, 1), step)
        a, r = dense(td.clone()), routed(td.clone())
        assert torch.equal(a["action"], r["action"]), step
    assert not torch.equal(r["action"], r["action_chunk"][:, 0].clamp(-1, 1))


def test_dense_mode_needs_no_action_context_and_writes_dense_gates():
    teacher = tiny_teacher()
    td = obs(2).exclude("prev_action", "action_delta", "action_delta_norm", "step_count")
    out = RoutedVLAPolicy(teacher, mode="dense", seed=0)(td)
    assert out["route", "token_mask"].all() and out["route", "layer_mask"].all()
    assert not out["route", "cache_hit"].any()
    with pytest.raises(KeyError, match="ActionContextTransform"):
        RoutedVLAPolicy(teacher, mode="tokens")(obs(2).exclude("prev_action"))
    with pytest.raises(KeyError, match="CognitionCacheTransform"):
        RoutedVLAPolicy(teacher, mode="cache")(obs(2))
    never = RoutedVLAPolicy(teacher, method="visual-similarity-cache", tau_cache=1.0)
    td = obs(2)
    for name, value in zip(CACHE, CacheState.empty(2, 4, 32), strict=True):
        td["cache", name] = value
    assert not never(td)["route", "cache_request"].any()  # tau_cache = 1.0 disables reuse
    with pytest.raises(ValueError, match="unknown mode"):
        RoutedVLAPolicy(teacher, mode="fast")
    with pytest.raises(ValueError, match="unknown method"):
        RoutedVLAPolicy(teacher, method="fastv")


def test_modes_parse_to_axes():
    assert parse_axes("dense") == set() and parse_axes("routed") == {"cache", "tokens", "layers"}
    assert parse_axes("tokens+layers") == {"tokens", "layers"}
    assert set(METHODS) == {
        "ac2",
        "visual-only",
        "fastv-style",
        "visual-similarity-cache",
        "static-layer-drop",
        "chunk-stride",
    }


def _count(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def test_flop_counter_drops_with_tokens_kept_and_layers_run_and_matches_route_flops():
    teacher = tiny_teacher(n_layers=6, d_model=64, n_heads=4)
    td = obs(1)
    dense = RoutedVLAPolicy(teacher, mode="dense", seed=0)
    f_dense = _count(lambda: dense(td.clone()))
    backbone = {}
    for keep in (1.0, 0.5, 0.2):
        for skip in (0, 2, 4):
            pol = RoutedVLAPolicy(
                teacher, mode="tokens+layers", keep_ratio=keep, num_layers_skipped=skip, seed=0
            )
            out = pol(td.clone())
            measured = _count(lambda pol=pol: pol(td.clone()))
            # the policy's own count agrees with FlopCounterMode
            assert abs(out["route", "flops"].item() - measured) / measured < 0.02
            assert out["route", "token_mask"].sum().item() == max(1, round(keep * 100))
            assert out["route", "layer_mask"].sum().item() == 6 - skip
            backbone[keep, skip] = measured
    # backbone FLOPs fall in proportion to the layers run and with the tokens kept
    d = teacher.config.d_model
    n_text = teacher.text.mask[td["task_id"].item()].sum().item()

    def per_layer(keep: float) -> int:
        s = round(keep * 100) + n_text + 2
        return 2 * s * d * d * 12 + 4 * s * s * d

    for keep in (1.0, 0.5, 0.2):
        for skip in (2, 4):
            assert backbone[keep, 0] - backbone[keep, skip] == skip * per_layer(keep)
    for keep in (0.5, 0.2):
        assert backbone[1.0, 0] - backbone[keep, 0] == 6 * (per_layer(1.0) - per_layer(keep))
    assert backbone[0.2, 4] < 0.2 * f_dense


@pytest.mark.parametrize("prune_after", [1, 3])
def test_pruning_after_layers_runs_them_on_every_token_and_counts_each_segment(prune_after):
    teacher = tiny_teacher(n_layers=6, d_model=64, n_heads=4)
    td = obs(1)
    kw = {"mode": "tokens+layers", "keep_ratio": 0.2, "num_layers_skipped": 2, "seed": 0}
    early = RoutedVLAPolicy(teacher, **kw)
    late = RoutedVLAPolicy(teacher, prune_after=prune_after, **kw)
    out = late(td.clone())
    measured = _count(lambda: late(td.clone()))
    assert abs(out["route", "flops"].item() - measured) / measured < 0.02
    d = teacher.config.d_model
    n_text = teacher.text.mask[td["task_id"].item()].sum().item()

    def per_layer(n_vision: int) -> int:
        s = n_vision + n_text + 2
        return 2 * s * d * d * 12 + 4 * s * s * d

    # the layers before the pruning that ran, on all 100 vision tokens instead of the 20 kept
    runs_before = int(out["route", "layer_mask"].reshape(-1)[:prune_after].sum())
    extra = runs_before * (per_layer(100) - per_layer(20))
    assert measured - _count(lambda: early(td.clone())) == extra
    with pytest.raises(ValueError, match="prune_after"):
        RoutedVLAPolicy(teacher, prune_after=6)
    with pytest.raises(ValueError, match="prune_after"):
        RoutingConfig(prune_after=-1)


def test_cache_hit_counts_no_backbone_flops_and_returns_the_stored_z():
    teacher = tiny_teacher()
    pol = RoutedVLAPolicy(teacher, mode="cache", tau_cache=0.0, seed=0)
    td = obs(1)
    for name, value in zip(
        ("z", "key", "valid", "age", "hits", "requests", "chunk"),
        CacheState.empty(1, 4, 32),
        strict=True,
    ):
        td["cache", name] = value
    first = pol(td.clone())
    assert first["route", "cache_request"].item() and not first["route", "cache_hit"].item()
    nxt = td.clone()
    for name in ("z", "key", "valid", "age", "hits", "requests", "chunk"):
        nxt["cache", name] = first["next", "cache", name]
    f_miss = _count(lambda: pol(td.clone()))
    f_hit = _count(lambda: pol(nxt.clone()))
    second = pol(nxt.clone())
    assert second["route", "cache_hit"].item()
    assert not second["route", "layer_mask"].any() and not second["route", "token_mask"].any()
    stored = first["next", "cache", "z"][0, 0]
    # the exact stored z: the DDIM chunk from the stored z equals the chunk from the hit
    pol.reset_noise(5)
    chunk_hit = pol(nxt.clone())["action_chunk"]
    chunk_ref = pol.model.teacher.sample_actions(
        stored[None], generator=torch.Generator().manual_seed(5)
    )
    assert torch.equal(chunk_hit, chunk_ref)
    bb = sum(
        2 * s * 32 * 32 * 12 + 4 * s * s * 32
        for s in [100 + teacher.text.mask[td["task_id"].item()].sum().item() + 2] * 3
    )
    assert f_miss - f_hit == bb + 2 * 9 * 32  # a hit skips the backbone and its proprio token
    assert second["route", "flops"].item() == pytest.approx(f_hit, rel=0.02)
    assert (
        second["next", "cache", "hits"].item() == 1
        and second["next", "cache", "requests"].item() == 2
    )


def test_lru_cache_refreshes_hits_and_evicts_the_oldest():
    k, d = 2, 3
    z = torch.zeros(1, k, d)
    key = torch.zeros(1, k, 2, dtype=torch.long)
    valid = torch.zeros(1, k, dtype=torch.bool)
    age = torch.zeros(1, k, dtype=torch.long)
    none = torch.tensor([-1])
    yes = torch.tensor([True])
    state = (z, key, valid, age)
    for i in (1, 2):
        state = cache_update(
            *state, torch.tensor([[0, i]]), torch.full((1, d), float(i)), hit_slot=none, write=yes
        )
    # a hit on key 1 refreshes it, so key 2 is the oldest and is evicted by key 3
    hit, _, slot = cache_lookup(state[0], state[1], state[2], torch.tensor([[0, 1]]))
    assert hit.item()
    state = cache_update(
        *state, torch.tensor([[0, 1]]), torch.zeros(1, d), hit_slot=slot, write=~hit
    )
    state = cache_update(
        *state, torch.tensor([[0, 3]]), torch.full((1, d), 3.0), hit_slot=none, write=yes
    )
    keys = sorted(state[1][0, :, 1].tolist())
    assert keys == [1, 3]
    h1, z1, _ = cache_lookup(state[0], state[1], state[2], torch.tensor([[0, 1]]))
    assert h1.item() and z1.tolist() == [[1.0] * d]


@pytest.mark.parametrize("max_age", [None, 1, 2])
def test_cache_max_age_bounds_how_long_a_cached_feature_is_reused(max_age):
    # the same observation at every step: the key always matches, so only the age limit
    # forces a recompute (None: every step after the first hits, the LRU refresh keeps it)
    pol = RoutedVLAPolicy(
        tiny_teacher(), mode="cache", tau_cache=0.0, seed=0, cache_max_age=max_age
    )
    td = obs(1)
    for name, value in zip(CACHE, CacheState.empty(1, 4, 32), strict=True):
        td["cache", name] = value
    hits, zs = [], []
    for _ in range(7):
        out = pol(td.clone())
        hits.append(bool(out["route", "cache_hit"].item()))
        zs.append(out["next", "cache", "z"][0].clone())
        for name in CACHE:
            td["cache", name] = out["next", "cache", name]
    if max_age is None:
        assert hits == [False] + [True] * 6
    else:  # a z serves max_age steps after the one that computed it, then it is recomputed
        period = [False] + [True] * max_age
        assert hits == (period * 7)[:7]
        # the expired entry is overwritten in place: one slot holds the key
        assert int(out["next", "cache", "valid"].sum()) == 1


def test_hit_chunk_shift_advances_a_hit_chunk_by_the_steps_since_its_feature_was_computed():
    # the same observation at every step, age limit 3: miss, then hits of lag 1, 2, 3, then a miss
    from ac2vla_rl.models.action_head import shift_chunk

    kw = dict(mode="cache", tau_cache=0.0, seed=0, cache_max_age=3)
    plain = RoutedVLAPolicy(tiny_teacher(), **kw)
    shifted = RoutedVLAPolicy(tiny_teacher(), hit_chunk="shift", **kw)
    tds = [obs(1), obs(1)]
    for td in tds:
        for name, value in zip(CACHE, CacheState.empty(1, 4, 32), strict=True):
            td["cache", name] = value
    lags = [0, 1, 2, 3, 0, 1]
    for lag in lags:
        a, b = plain(tds[0].clone()), shifted(tds[1].clone())
        assert bool(b["route", "cache_hit"].item()) == (lag > 0)
        want = shift_chunk(a["action_chunk"], torch.tensor([lag]))
        assert torch.equal(b["action_chunk"], want)
        assert torch.equal(b["action"], want[:, 0].clamp(-1, 1))
        for td, out in zip(tds, (a, b), strict=True):
            for name in CACHE:
                td["cache", name] = out["next", "cache", name]
    assert not torch.equal(a["action_chunk"], b["action_chunk"])  # the last step, lag 1
    with pytest.raises(ValueError, match="hit_chunk 'shift' needs a cache_max_age"):
        RoutedVLAPolicy(tiny_teacher(), mode="cache", hit_chunk="shift")
    with pytest.raises(ValueError, match="unknown hit_chunk 'fresh'; accepted: decode, shift"):
        RoutedVLAPolicy(tiny_teacher(), mode="cache", hit_chunk="fresh", cache_max_age=2)


def test_hit_chunk_shift_leaves_a_found_but_unrequested_key_unshifted():
    # two envs hold still, so both keys are in the cache at step 1; tau_cache is set between
    # their p_cache, so env `hit` reuses and the other env's found key is a miss (no shift)
    kw = dict(mode="cache", seed=0, cache_max_age=3, tau_cache=0.0)
    plain = RoutedVLAPolicy(tiny_teacher(), **kw)
    shifted = RoutedVLAPolicy(tiny_teacher(), hit_chunk="shift", **kw)
    td = obs(2)
    for name, value in zip(CACHE, CacheState.empty(2, 4, 32), strict=True):
        td["cache", name] = value
    outs = [plain(td.clone()), shifted(td.clone())]
    assert torch.equal(outs[0]["action_chunk"], outs[1]["action_chunk"])  # two misses
    for name in CACHE:
        td["cache", name] = outs[0]["next", "cache", name]
    probe = plain(td.clone())  # both found and requested: read p_cache (both draw noise alike)
    shifted(td.clone())
    p = probe["gates", "cache"].reshape(-1)
    assert probe["route", "cache_hit"].all() and p[0] != p[1]
    hit = int(p.argmax())
    for pol in (plain, shifted):
        pol.model.routing.tau_cache = float(p.mean())
    a, b = plain(td.clone()), shifted(td.clone())
    assert b["route", "cache_hit"].reshape(-1).tolist() == [i == hit for i in range(2)]
    miss = 1 - hit
    assert torch.equal(a["action_chunk"][miss], b["action_chunk"][miss])
    assert not torch.equal(a["action_chunk"][hit], b["action_chunk"][hit])


def test_hit_chunk_stored_reuses_the_cached_chunk_advanced_and_never_runs_the_head_on_a_hit():
    from ac2vla_rl.models.action_head import shift_chunk
    from ac2vla_rl.models.flops import head_flops

    kw = dict(mode="cache", tau_cache=0.0, seed=0, cache_max_age=3)
    decode = RoutedVLAPolicy(tiny_teacher(), **kw)
    stored = RoutedVLAPolicy(tiny_teacher(), hit_chunk="stored", **kw)
    calls = []
    head = stored.vla.sample_actions
    stored.vla.sample_actions = lambda z, **k: calls.append(z.shape[0]) or head(z, **k)
    tds = [obs(1), obs(1)]
    for td in tds:
        for name, value in zip(CACHE, CacheState.empty(1, 4, 32), strict=True):
            td["cache", name] = value
    first = None
    for lag in [0, 1, 2, 3, 0, 1]:
        a, b = decode(tds[0].clone()), stored(tds[1].clone())
        assert bool(b["route", "cache_hit"].item()) == (lag > 0)
        if lag == 0:  # a miss: the head ran and its chunk went into the cache beside z
            first = b["action_chunk"].clone()
            assert torch.equal(b["next", "cache", "chunk"][0, :1].reshape(first.shape), first)
        else:
            assert torch.equal(b["action_chunk"], shift_chunk(first, torch.tensor([lag])))
            saved = head_flops(stored.config, 1, None)
            assert b["route", "flops"].item() == pytest.approx(a["route", "flops"].item() - saved)
        for td, out in zip(tds, (a, b), strict=True):
            for name in CACHE:
                td["cache", name] = out["next", "cache", name]
    assert calls == [1, 1]  # the two misses only


def test_shift_chunk_repeats_the_last_action_and_entry_lag_counts_from_the_write():
    from ac2vla_rl.models.action_head import shift_chunk
    from ac2vla_rl.models.cache import entry_lag

    c = torch.arange(12.0).reshape(1, 4, 3).repeat(3, 1, 1)
    out = shift_chunk(c, torch.tensor([0, 1, 9]))
    assert torch.equal(out[0], c[0])
    assert torch.equal(out[1], torch.cat((c[1, 1:], c[1, 3:])))
    assert torch.equal(out[2], c[2, 3:].expand(4, 3))
    age = torch.tensor([[0, 2, 5]])
    assert entry_lag(age.expand(3, 3), torch.tensor([0, 2, -1])).tolist() == [1, 6, 0]


def test_fresh_entries_expire_at_max_age_and_writes_replace_the_expired_key():
    valid = torch.tensor([[True, True, False]])
    age = torch.tensor([[0, 3, 0]])
    from ac2vla_rl.models.cache import fresh_entries

    assert torch.equal(fresh_entries(valid, age, None), valid)
    assert fresh_entries(valid, age, 3).tolist() == [[True, False, False]]
    key = torch.tensor([[[0, 1], [0, 2], [0, 0]]])
    z = torch.zeros(1, 3, 2)
    # key 2 expired: its rewrite goes into its own slot, not the free one, and is not refreshed
    out = cache_update(
        z,
        key,
        valid,
        age,
        torch.tensor([[0, 2]]),
        torch.ones(1, 2),
        hit_slot=torch.tensor([-1]),
        write=torch.tensor([True]),
        refresh_hits=False,
    )
    assert out[2].tolist() == [[True, True, False]] and out[3].tolist() == [[1, 0, 0]]
    assert out[0][0, 1].tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="cache_max_age"):
        RoutedVLAPolicy(tiny_teacher(), mode="cache", cache_max_age=0)


def test_cache_key_joins_quantised_delta_and_vision_hash():
    proj = hash_projection(8, 12, seed=0)
    v = torch.randn(3, 8)
    norm = delta_proxy(torch.tensor([[0.0] * 7, [0.3] + [0.0] * 6, [5.0] * 7]))
    key = cache_key(norm, v, proj, num_bins=8, max_norm=1.0)
    assert key[:, 0].tolist() == [0, 2, 7]
    assert torch.equal(key[:, 1], vision_hash(v, proj))
    assert bool((key[:, 1] >= 0).all())


def test_hash_is_stable_under_tiny_noise_and_differs_between_scenes():
    teacher = tiny_teacher()
    routed = RoutedVLA(teacher)
    g = torch.Generator().manual_seed(0)
    # scenes: a shared background with a bright square at random places
    px = torch.full((64, 3, 84, 84), 90, dtype=torch.uint8)
    for i in range(64):
        y, x = torch.randint(0, 70, (2,), generator=g).tolist()
        px[i, i % 3, y : y + 14, x : x + 14] = 250
    routed.calibrate_hash(px)
    v_bar = teacher.encode_vision(px).detach().mean(1)
    h = vision_hash(v_bar, routed.hash_proj, routed.hash_center, routed.hash_scale)
    noise = 1e-3 * v_bar.std() * torch.randn(v_bar.shape, generator=g)
    noisy = vision_hash(v_bar + noise, routed.hash_proj, routed.hash_center, routed.hash_scale)
    stable = (h == noisy).float().mean().item()
    pairs = ~torch.eye(64, dtype=torch.bool)
    differ = (h[:, None] != h[None, :])[pairs].float().mean().item()  # scene pairs told apart
    assert stable >= 0.9, stable
    assert differ >= 0.95, differ
    # uncalibrated, the shared background dominates and scenes collide far more often
    raw = vision_hash(v_bar, routed.hash_proj)
    assert raw.unique().numel() < h.unique().numel()


def test_calibration_travels_with_checkpoints(tmp_path):
    from ac2vla_rl.policy import add_vision_pool_stats

    teacher = tiny_teacher()
    path = tmp_path / "dense.pt"
    DenseVLAPolicy(teacher).save_checkpoint(path)
    px = torch.randint(0, 256, (8, 3, 84, 84), dtype=torch.uint8)
    with pytest.warns(UserWarning, match="uncalibrated"):
        RoutedVLAPolicy.from_checkpoint(path, mode="cache")
    stats = add_vision_pool_stats(path, px)
    pol = RoutedVLAPolicy.from_checkpoint(path, mode="cache")
    assert pol.model.hash_calibrated and torch.equal(pol.model.hash_center, stats["mean"])
    pol.model.calibrate_hash(mean=torch.zeros(32), std=torch.full((32,), 2.0))
    pol.save_router(tmp_path / "r.pt")
    back = RoutedVLAPolicy.from_checkpoint(path, tmp_path / "r.pt", mode="cache")
    assert torch.equal(back.model.hash_scale, torch.full((32,), 2.0))  # the router's wins


def test_baseline_methods_run_and_decide_their_own_axis():
    teacher = tiny_teacher(n_layers=4)
    td = obs(2)
    for name, value in zip(
        ("z", "key", "valid", "age", "hits", "requests", "chunk"),
        CacheState.empty(2, 4, 32),
        strict=True,
    ):
        td["cache", name] = value
    fast = RoutedVLAPolicy(teacher, method="fastv-style", keep_ratio=0.3, fastv_layer=1)(td.clone())
    assert (
        fast["route", "token_mask"].sum(-1).tolist() == [30, 30]
        and fast["route", "layer_mask"].all()
    )
    static = RoutedVLAPolicy(teacher, method="static-layer-drop", static_drop=[1, 2])(td.clone())
    assert static["route", "layer_mask"].tolist() == [[True, False, False, True]] * 2
    sim = RoutedVLAPolicy(teacher, method="visual-similarity-cache")(td.clone())
    assert sim["route", "cache_request"].all() and sim["route", "token_mask"].all()
    vis = RoutedVLAPolicy(teacher, method="visual-only", keep_ratio=0.5, num_layers_skipped=1)(
        td.clone()
    )
    assert vis["route", "token_mask"].sum(-1).tolist() == [50, 50]
    assert vis["route", "layer_mask"].sum(-1).tolist() == [3, 3]


@pytest.mark.parametrize("method", ["ac2", "fastv-style", "static-layer-drop"])
def test_writing_into_a_step_output_in_place_leaves_the_next_step_unchanged(method):
    # TensorDict ``set`` into an existing entry writes in place; a mask that was a view of a
    # policy buffer (the static drop's, once) took every later step's layers to none
    teacher = tiny_teacher(n_layers=4)
    kw = dict(method=method, static_drop=[1], seed=0)
    if method == "ac2":
        kw["mode"] = "tokens+layers"  # no cache: the same observation twice
    pol = RoutedVLAPolicy(teacher, **kw)
    td = obs(2)
    first = pol(td.clone())
    kept = {k: first["route", k].clone() for k in ("token_mask", "layer_mask")}
    for key in ("token_mask", "layer_mask", "token_scores", "layer_probs", "flops"):
        value = first.get(("route", key), None)
        if value is not None:
            value.zero_()
    again = pol(td.clone())
    assert again["route", "layer_mask"].sum().item() > 0
    assert again["route", "token_mask"].sum().item() > 0
    for key, value in kept.items():
        assert torch.equal(again["route", key], value), key


def test_fastv_style_equals_dense_when_keeping_every_token():
    teacher = tiny_teacher(n_layers=4)
    td = obs(2)
    dense = RoutedVLAPolicy(teacher, mode="dense", seed=1)(td.clone())
    fast = RoutedVLAPolicy(teacher, method="fastv-style", keep_ratio=1.0, seed=1)(td.clone())
    torch.testing.assert_close(dense["action_chunk"], fast["action_chunk"], atol=1e-5, rtol=0)


def test_router_checkpoint_round_trip_and_teacher_mismatch(tmp_path):
    teacher = tiny_teacher()
    path = tmp_path / "dense.pt"
    DenseVLAPolicy(teacher).save_checkpoint(path)
    pol = RoutedVLAPolicy(teacher, mode="routed", seed=0)
    with torch.no_grad():
        pol.model.router.layer_head.bias.fill_(-3.0)
    rpath = tmp_path / "router.pt"
    pol.save_router(rpath, metadata={"note": "test"})
    assert torch.load(rpath, weights_only=True)["format"] == "ac2vla_rl.router"
    back = RoutedVLAPolicy.from_checkpoint(path, rpath, mode="routed", seed=0)
    for a, b in zip(
        pol.model.router.state_dict().values(), back.model.router.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    other = tmp_path / "other.pt"
    DenseVLAPolicy(tiny_teacher(n_layers=2)).save_checkpoint(other)
    with pytest.raises(ValueError, match="another teacher"):
        RoutedVLAPolicy.from_checkpoint(other, rpath)
    with pytest.raises(FileNotFoundError):
        RoutedVLAPolicy.from_checkpoint(path, tmp_path / "missing.pt")


def test_docstring_examples_run():
    import ac2vla_rl.models.cache
    import ac2vla_rl.models.compaction
    import ac2vla_rl.models.layer_skip
    import ac2vla_rl.models.routed
    import ac2vla_rl.models.router
    import ac2vla_rl.policy
    import ac2vla_rl.policy.routed

    for mod in (
        ac2vla_rl.models.cache,
        ac2vla_rl.models.compaction,
        ac2vla_rl.models.layer_skip,
        ac2vla_rl.models.routed,
        ac2vla_rl.models.router,
        ac2vla_rl.policy,
        ac2vla_rl.policy.routed,
    ):
        result = doctest.testmod(mod)
        assert result.failed == 0 and result.attempted > 0, mod.__name__


def test_router_checkpoint_restores_its_routing_options_and_arguments_override(tmp_path):
    teacher = tiny_teacher()
    path = tmp_path / "dense.pt"
    DenseVLAPolicy(teacher).save_checkpoint(path)
    saved = RoutedVLAPolicy(teacher, keep_ratio=0.3, tau_cache=0.5, method="visual-only")
    saved.save_router(tmp_path / "r.pt")
    back = RoutedVLAPolicy.from_checkpoint(path, tmp_path / "r.pt")
    assert back.routing == saved.routing
    assert (back.routing.keep_ratio, back.routing.tau_cache, back.routing.method) == (
        0.3,
        0.5,
        "visual-only",
    )
    td = obs(2)
    for name, value in CacheState.empty(2, 4, 32)._asdict().items():
        td["cache", name] = value
    assert back(td)["route", "token_mask"].sum(-1).tolist() == [30, 30]
    over = RoutedVLAPolicy.from_checkpoint(path, tmp_path / "r.pt", keep_ratio=0.6)
    assert over.routing.keep_ratio == 0.6 and over.routing.tau_cache == 0.5
    assert over.routing.method == "visual-only"
    with pytest.raises(TypeError, match="unknown routing option"):
        RoutedVLAPolicy.from_checkpoint(path, tmp_path / "r.pt", keep_raito=0.6)


def test_evaluate_flags_override_a_router_checkpoints_routing_options(tmp_path, monkeypatch):
    # the evaluation command (train/evaluate.py is a thin call to it)
    import ac2vla_rl.eval.evaluate as script

    teacher = tiny_teacher()
    path = tmp_path / "dense.pt"
    DenseVLAPolicy(teacher).save_checkpoint(path)
    RoutedVLAPolicy(teacher, keep_ratio=0.3, tau_cache=0.5).save_router(tmp_path / "r.pt")
    built = {}

    def fake_evaluate(policy, task, **kw):
        built["routing"] = policy.policy.routing  # evaluate.py wraps it in TimedPolicy
        return {
            "successes": 0,
            "episodes": 0,
            "success_rate": 0.0,
            "ci95": (0.0, 0.0),
            "mean_length": 0.0,
            "wall_s": 0.0,
        }

    monkeypatch.setattr(script, "evaluate_success", fake_evaluate)
    argv = ["--checkpoint", str(path), "--router", str(tmp_path / "r.pt"), "--tasks", "Lift"]
    script.main([*argv, "--out-dir", str(tmp_path)])
    assert (built["routing"].keep_ratio, built["routing"].tau_cache) == (0.3, 0.5)
    assert built["routing"].mode == "routed"  # the saved mode, not the script's dense default
    script.main([*argv, "--out-dir", str(tmp_path), "--keep-ratio", "0.6"])
    assert (built["routing"].keep_ratio, built["routing"].tau_cache) == (0.6, 0.5)


def test_rekey_coarsens_the_cache_key_and_travels_with_the_router(tmp_path):
    from ac2vla_rl.policy.routed import load_router

    pol = RoutedVLAPolicy(tiny_teacher(), seed=0)
    V = torch.randn(2, 100, 32)
    cache = CacheState.empty(2, 4, 32)
    norm = torch.tensor([[0.3], [0.3]])
    assert pol.model.lookup(V, norm, cache).key[:, 0].tolist() == [2, 2]
    pol.model.rekey(hash_bits=4, delta_max_norm=2.0)
    assert pol.model.hash_proj.shape == (32, 4)
    assert pol.model.lookup(V, norm, cache).key[:, 0].tolist() == [1, 1]
    pol.save_router(tmp_path / "r.pt")
    router, _ = load_router(tmp_path / "r.pt", pol.config)
    assert router.config.hash_bits == 4 and router.config.delta_max_norm == 2.0
    with pytest.raises(ValueError, match="delta_max_norm"):
        pol.model.rekey(delta_max_norm=0.0)


def test_another_teacher_with_the_default_router_warns_that_its_router_is_untrained(tmp_path):
    import warnings

    path = tmp_path / "dense.pt"
    DenseVLAPolicy(tiny_teacher()).save_checkpoint(path)
    with pytest.warns(UserWarning, match="not the shipped teacher.*untrained"):
        pol = RoutedVLAPolicy.from_checkpoint(path, mode="tokens")
    assert pol.model.router is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RoutedVLAPolicy.from_checkpoint(path, "none", mode="tokens")  # asked for: no warning
        # a method without a router has nothing untrained to warn of
        RoutedVLAPolicy.from_checkpoint(path, method="fastv-style", mode="tokens")
