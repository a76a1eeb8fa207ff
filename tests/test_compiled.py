"""The compiled inference path: it computes what the eager path computes, and its graphs stay
bounded.

Equality is checked in float64: the teacher's DDIM head amplifies a one-ulp change of ``z`` in
float32 to about 1e-4 in the actions (the eager path alone does that too), so float32 actions
of two correct implementations need not agree to 1e-5; in float64 they agree to 1e-9 and a
wrong graph differs by far more. Float32 is checked at the feature ``z``.

Inductor's kernels are checked against eager by the dense tests and one routed one. The tests of
the logic around them (bucketing, sub-batches, signatures, skipped guards, graph counts,
options changed in place, pickling) take the ``dynamo_only`` fixture: the ``eager`` backend
captures the same dynamo graphs with the same guards and runs them without compiling kernels,
which from a cold cache takes minutes on the 2-core CI machine.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict

from ac2vla_rl.keys import ACTION_CHUNK, CACHE, CACHE_HIT, LAYER_MASK, TOKEN_MASK
from ac2vla_rl.models import DenseVLA, VLAConfig
from ac2vla_rl.models.compiled import BATCH_BUCKETS, CompiledVLA, batch_bucket, pad_batch
from ac2vla_rl.models.routed import FUSED_LAYER_SETS
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

CFG = VLAConfig(
    image_size=32,
    d_model=16,
    n_heads=2,
    n_layers=3,
    head_width=16,
    head_heads=2,
    max_text_tokens=6,
    text_dim=8,
)


def teacher(dtype: torch.dtype = torch.float64) -> DenseVLA:
    torch.manual_seed(0)
    vla = DenseVLA(CFG)
    for p in vla.head.parameters():  # a non-zero head, so actions depend on everything
        torch.nn.init.normal_(p, std=0.3)
    return vla.to(dtype).eval()


def frames(n: int, batch: int, *, pool: int | None = None, seed: int = 0) -> list[TensorDict]:
    """``n`` steps of ``batch`` envs; with ``pool`` the images repeat (so cache keys match)."""
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (pool or n * batch, 3, 32, 32), dtype=torch.uint8, generator=g)
    out = []
    for t in range(n):
        idx = torch.randint(0, images.shape[0], (batch,), generator=g)
        out.append(
            TensorDict(
                {
                    "pixels": images[idx],
                    "proprio": torch.randn(batch, CFG.proprio_dim, generator=g),
                    "task_id": torch.randint(0, 2, (batch, 1), generator=g),
                    "prev_action": torch.rand(batch, 7, generator=g) * 2 - 1,
                    "action_delta_norm": torch.zeros(batch, 1),
                    "step_count": torch.full((batch, 1), t, dtype=torch.long),
                },
                [batch],
            )
        )
    return out


def rollout(policy, steps: list[TensorDict]) -> list[TensorDict]:
    """The policy over the steps, carrying its cache state from step to step."""
    state = None
    if getattr(policy, "needs_cache", False):
        state = policy.cache_transform().forward(steps[0].clone()).select(CACHE)
    outs = []
    for frame in steps:
        td = frame.clone()
        if state is not None:
            td.update(state)
        out = policy(td)
        if state is not None:
            state = out.get("next").select(CACHE).clone()
        outs.append(out)
    return outs


def test_batch_bucket_rounds_up_to_the_next_bucket():
    assert [batch_bucket(n) for n in (1, 2, 3, 5, 128, 129)] == [1, 2, 4, 8, 128, 256]
    assert batch_bucket(3, (2, 6)) == 6
    with pytest.raises(ValueError, match="batch size"):
        batch_bucket(0)


def test_pad_batch_repeats_the_first_row_and_keeps_none():
    x = torch.arange(6.0).reshape(3, 2)
    assert pad_batch(x, 5)[3:].tolist() == [[0.0, 1.0], [0.0, 1.0]]
    assert pad_batch(x, 3) is x and pad_batch(None, 4) is None


def test_compiled_vla_rejects_an_unknown_mode_or_bad_buckets():
    with pytest.raises(ValueError, match="compile mode"):
        CompiledVLA(teacher(), mode="fastest")
    with pytest.raises(ValueError, match="buckets"):
        CompiledVLA(teacher(), buckets=(4, 2))
    with pytest.raises(ValueError, match="unknown compile backend 'fast'; accepted: .*inductor"):
        CompiledVLA(teacher(), backend="fast")
    with pytest.raises(ValueError, match="'max-autotune' is inductor's"):
        CompiledVLA(teacher(), mode="max-autotune", backend="eager")
    assert CompiledVLA(teacher()).backend == "inductor"


def test_vision_matmul_equals_the_convolution():
    vla = teacher()
    px = frames(1, 3)[0]["pixels"]
    with torch.no_grad():
        assert torch.allclose(vla.vision.forward_matmul(px), vla.vision(px), atol=1e-12)


def test_compiled_dense_policy_equals_eager_in_float64():
    eager = DenseVLAPolicy(teacher(), seed=0)
    fast = DenseVLAPolicy(teacher(), seed=0, compile=True)
    assert fast.compiled and not eager.compiled
    steps = frames(3, 3)
    for a, b in zip(rollout(eager, steps), rollout(fast, steps), strict=True):
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9
    # batch 3 runs in the bucket of 4: one graph per stage
    assert {g[0] for g in fast.vla.compiled.graphs} == {"vision", "block", "ddim"}
    assert fast.vla.compiled.num_graphs == 3


def test_compiled_dense_policy_with_token_mixing_equals_eager_in_float64():
    def mixed():
        torch.manual_seed(0)
        vla = DenseVLA(replace(CFG, vision_mixer=1, vision_mixer_kernel=3))
        for p in [*vla.head.parameters(), *vla.vision.mixer.parameters()]:
            torch.nn.init.normal_(p, std=0.3)
        return vla.to(torch.float64).eval()

    eager = DenseVLAPolicy(mixed(), seed=0)
    fast = DenseVLAPolicy(mixed(), seed=0, compile=True)
    steps = frames(2, 1)
    for a, b in zip(rollout(eager, steps), rollout(fast, steps), strict=True):
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9


def test_compiled_dense_feature_equals_eager_in_float32():
    vla = teacher(torch.float32)
    obs = frames(1, 2)[0]
    args = (obs["pixels"], obs["proprio"], obs["task_id"])
    with torch.no_grad():
        z_eager = vla.forward_z(*args)
        vla.compile_inference()
        z_fast = vla.forward_z(*args)
    assert (z_eager - z_fast).abs().max() < 1e-5


def test_compiled_path_is_not_used_with_gradients_on():
    vla = teacher(torch.float32)
    vla.compile_inference()
    obs = frames(1, 1)[0]
    z = vla.forward_z(obs["pixels"], obs["proprio"], obs["task_id"])
    assert z.requires_grad and vla.compiled.num_graphs == 0


@pytest.mark.parametrize(
    "options",
    [
        {"mode": "routed", "num_layers_skipped": 1},
        {"mode": "cache"},
        {"mode": "tokens", "token_weighting": "cells"},
        {"mode": "layers", "num_layers_skipped": 1},
        {"mode": "routed", "cache_max_age": 2, "token_weighting": "cells"},
        {"mode": "routed", "cache_max_age": 2, "hit_chunk": "stored"},
        {"mode": "cache", "cache_max_age": 3, "hit_chunk": "shift"},
        {"mode": "routed", "reuse": "latest", "cache_max_age": 3, "hit_chunk": "stored"},
        {"method": "fastv-style", "fastv_layer": 1},
        {"method": "visual-similarity-cache"},
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()),
)
def test_compiled_routed_policy_equals_eager_in_float64(options, request):
    if options != {"mode": "routed", "num_layers_skipped": 1}:  # that one: inductor's kernels
        request.getfixturevalue("dynamo_only")

    def make(compile):
        torch.manual_seed(1)
        return RoutedVLAPolicy(teacher(), seed=0, compile=compile, **options).double()

    eager, fast = make(False), make(True)
    steps = frames(6, 3, pool=4)  # repeated images: cache hits and a changing sub-batch
    outs_e, outs_f = rollout(eager, steps), rollout(fast, steps)
    for a, b in zip(outs_e, outs_f, strict=True):
        for key in (CACHE_HIT, TOKEN_MASK, LAYER_MASK):
            assert torch.equal(a[key], b[key]), key
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9
    if "cache" in eager.model.axes:
        assert any(bool(o[CACHE_HIT].any()) for o in outs_e)  # the check covered hits


def test_a_compiled_routed_step_follows_options_changed_in_place_after_its_graphs_are_built(
    dynamo_only,
):
    # built graphs run with most dynamo guards skipped (CompiledVLA._run): an option changed in
    # place on the same model must still give a new signature, and so the right graph
    def make(compile, **options):
        torch.manual_seed(1)
        policy = RoutedVLAPolicy(teacher(), seed=0, compile=compile, mode="tokens", **options)
        return policy.double()

    fast = make(True, keep_ratio=0.4)
    steps = frames(3, 1)
    rollout(fast, steps)
    rollout(fast, steps)  # the second pass runs the built graphs with guards skipped
    n_v = fast.vla.config.n_vision
    fast.model.routing.keep_ratio = 0.75
    fast.model.routing.token_weighting = "cells"
    eager = make(False, keep_ratio=0.75, token_weighting="cells")
    fast.reset_noise(0)
    for a, b in zip(rollout(eager, steps), rollout(fast, steps), strict=True):
        assert int(b[TOKEN_MASK].sum()) == round(0.75 * n_v)
        assert torch.equal(a[TOKEN_MASK], b[TOKEN_MASK])
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9


def test_compiled_stages_skip_guards_only_for_a_signature_seen_before(monkeypatch, dynamo_only):
    vla = teacher()
    fast = vla.compile_inference()
    stances = []
    real = torch.compiler.set_stance

    def spy(*args, **kwargs):
        stances.append(kwargs.get("skip_guard_eval_unsafe", False))
        return real(*args, **kwargs)

    monkeypatch.setattr(torch.compiler, "set_stance", spy)
    z, noise = torch.randn(1, CFG.d_model).double(), torch.randn(1, 16, 7).double()
    with torch.no_grad():
        first = fast.ddim(z, noise, 4)
        again = fast.ddim(z, noise, 4)  # seen: guards skipped
        other = fast.ddim(z, noise, 3)  # another constant: a new signature, every guard
        eager = vla.head.ddim(z, noise, 3)
    assert stances == [True]
    assert torch.equal(first, again)
    assert (other - eager).abs().max() < 1e-6  # 3 DDIM steps, not the 4 of the first graph
    fast.skip_guards = False
    with torch.no_grad():
        fast.ddim(z, noise, 4)
    assert stances == [True]


def test_a_seen_stage_under_another_global_state_compiles_again_instead_of_failing(dynamo_only):
    vla = teacher()
    fast = vla.compile_inference()
    z, noise = torch.randn(1, CFG.d_model).double(), torch.randn(1, 16, 7).double()
    threads = torch.get_num_threads()
    tf32 = torch.backends.cuda.matmul.allow_tf32
    with torch.no_grad():
        first = fast.ddim(z, noise, 4)
        fast.ddim(z, noise, 4)
        try:
            torch.set_num_threads(1 if threads > 1 else 2)  # in the signature: a new graph
            fewer = fast.ddim(z, noise, 4)
            torch.set_num_threads(threads)
            # not in the signature: dynamo's global-state guard fails under the skipped
            # guards, and the call falls back to every guard (and compiles)
            torch.backends.cuda.matmul.allow_tf32 = not tf32
            other = fast.ddim(z, noise, 4)
        finally:
            torch.set_num_threads(threads)
            torch.backends.cuda.matmul.allow_tf32 = tf32
    assert (fewer - first).abs().max() < 1e-9 and (other - first).abs().max() < 1e-9


def test_compiled_graphs_stay_bounded_over_200_steps_with_a_changing_sub_batch(dynamo_only):
    torch.manual_seed(1)
    policy = RoutedVLAPolicy(
        teacher(torch.float32), seed=0, compile=True, mode="routed", num_layers_skipped=1
    )
    steps = frames(200, 4, pool=6)
    torch._dynamo.utils.counters.clear()
    outs = rollout(policy, steps)
    misses = {int((~o[CACHE_HIT]).sum()) for o in outs}
    assert len(misses - {0}) >= 3  # the sub-batch of misses did change
    graphs = policy.vla.compiled.graphs
    # front, write-back and head: the batch of 4 (one graph each). Blocks: the sub-batch buckets 1, 2 and 4, times the
    # sequences (one per task's instruction length, and the padded one of a mixed sub-batch).
    # The fused backbone (lines 12-16 as one graph): the same, per set of executed layers, for
    # at most FUSED_LAYER_SETS sets
    buckets = {b for b in BATCH_BUCKETS if b <= 4}
    sequences = 2 + 1
    fused = [g for g in graphs if isinstance(g[0], tuple) and g[0][0] == "fused"]
    fused_sets = {g[0][1] for g in fused}
    assert fused and 1 <= len(fused_sets) <= FUSED_LAYER_SETS  # the fused path ran
    n_layers = policy.vla.config.n_layers
    assert all(len(layers) == n_layers - 1 for layers in fused_sets)  # one layer skipped
    assert {g[0] for g in graphs if g not in fused} == {"front", "block", "write_back", "ddim"}
    assert len([g for g in graphs if g[0] in ("front", "write_back", "ddim")]) == 3
    assert len([g for g in graphs if g[0] == "block"]) <= len(buckets) * sequences
    assert len(fused) <= FUSED_LAYER_SETS * len(buckets) * sequences
    assert policy.vla.compiled.num_graphs <= 3 + (1 + FUSED_LAYER_SETS) * len(buckets) * sequences
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] <= policy.vla.compiled.num_graphs


def test_a_pickled_compiled_policy_compiles_again_and_acts_alike(dynamo_only):
    import pickle

    policy = DenseVLAPolicy(teacher(), seed=0, compile=True)
    copy = pickle.loads(pickle.dumps(policy))  # what a spawned evaluation worker receives
    assert copy.compiled and copy.vla.compiled is not policy.vla.compiled
    assert copy.vla.compiled.backend == policy.vla.compiled.backend == "eager"
    steps = frames(2, 1)
    for a, b in zip(rollout(policy, steps), rollout(copy, steps), strict=True):
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9
