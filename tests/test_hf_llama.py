"""A Hugging Face Llama routed through the seam (``ac2vla_rl.models.hf_llama``): forced-dense
routing equals the dense model, compaction equals masked dense attention, a skipped layer is not
called, the cost model matches ``FlopCounterMode``, the cache reuses ``z`` on a repeated frame,
and one distillation step trains the router alone. Tiny random configurations (no download)."""

from __future__ import annotations

import pytest
import torch

transformers = pytest.importorskip("transformers")

from transformers import LlamaConfig  # noqa: E402

from ac2vla_rl.distill.trainer import DistillOptions, train_step  # noqa: E402
from ac2vla_rl.models.cache import CacheState  # noqa: E402
from ac2vla_rl.models.executor import run_backbone  # noqa: E402
from ac2vla_rl.models.flops import measure_flops  # noqa: E402
from ac2vla_rl.models.hf_llama import LlamaBackbone, llama_flops, llama_vla  # noqa: E402
from ac2vla_rl.models.routable import RoutableBackbone, RoutableVLA, check_routable  # noqa: E402
from ac2vla_rl.models.routed import RoutedVLA  # noqa: E402
from ac2vla_rl.models.routing import RoutingConfig  # noqa: E402
from ac2vla_rl.policy import RoutedVLAPolicy  # noqa: E402


def llama_config(layers: int = 3, **kw) -> LlamaConfig:
    base = dict(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        vocab_size=8,
    )
    return LlamaConfig(**{**base, **kw})


def tiny_llama_vla(layers: int = 3, **kw):
    return llama_vla(llama_config(layers), seed=0, image_size=32, **kw).eval()


def obs(b: int = 2, seed: int = 0, image_size: int = 32):
    g = torch.Generator().manual_seed(seed)
    pixels = torch.randint(0, 256, (b, 3, image_size, image_size), generator=g, dtype=torch.uint8)
    return pixels, torch.randn(b, 9, generator=g), torch.arange(b)[:, None] % 4


def step(routed: RoutedVLA, pixels, proprio, task_id, cache=None, seed: int = 0):
    b = pixels.shape[0]
    return routed.step(
        pixels,
        proprio,
        task_id,
        prev_action=torch.zeros(b, 7),
        delta_norm=torch.zeros(b, 1),
        step_count=torch.zeros(b, 1),
        cache=cache,
        generator=torch.Generator().manual_seed(seed),
    )


def count_layer_calls(backbone: LlamaBackbone) -> list[list[int]]:
    """Per decoder layer, the batch size of every call (forward hooks)."""
    calls: list[list[int]] = [[] for _ in backbone.model.layers]
    for i, layer in enumerate(backbone.model.layers):
        layer.register_forward_hook(lambda m, args, out, i=i: calls[i].append(args[0].shape[0]))
    return calls


def test_the_llama_vla_implements_the_routing_interface():
    vla = tiny_llama_vla()
    assert isinstance(vla, RoutableVLA) and isinstance(vla.backbone, RoutableBackbone)
    check_routable(vla)
    with pytest.raises(TypeError, match="is not a RoutableVLA"):
        check_routable(torch.nn.Linear(2, 2))


def test_forced_dense_routing_equals_the_dense_llama_vla():
    vla = tiny_llama_vla()
    pixels, proprio, task_id = obs()
    with torch.no_grad():
        z = vla.forward_z(pixels, proprio, task_id)
        chunk = vla.sample_actions(z, torch.Generator().manual_seed(0))
    out = step(RoutedVLA(vla, routing=RoutingConfig(mode="dense")), pixels, proprio, task_id)
    assert torch.equal(out.z, z) and torch.equal(out.chunk, chunk)
    assert out.token_mask.all() and out.layer_mask.all()


@pytest.mark.parametrize("causal", [True, False])
def test_compaction_equals_masked_dense_attention_in_float64(causal):
    vla = llama_vla(llama_config(), seed=0, image_size=32, causal=causal).double().eval()
    pixels, proprio, task_id = obs(3)
    with torch.no_grad():
        V = vla.encode_vision(pixels)
        E, mask = vla.embed_text(task_id)
        g = torch.Generator().manual_seed(3)
        keep = torch.rand(3, V.shape[1], generator=g).argsort(-1) < 7  # 7 of 16 per row
        layer_mask = torch.tensor([[True, False, True], [True, True, True], [True, True, False]])
        z_c, n = vla.compacted_z(V, E, mask, proprio.double(), keep, layer_mask)
        tokens, positions, kpm = vla.assemble(V, E, mask, proprio.double())
        rest = torch.ones(3, tokens.shape[1] - V.shape[1], dtype=torch.bool)
        key_mask = torch.cat((keep, rest), dim=1)
        key_mask = key_mask if kpm is None else key_mask & kpm
        z_m = run_backbone(vla.backbone, tokens, positions, key_mask, layers=layer_mask).z
    assert (n < tokens.shape[1]).all()
    torch.testing.assert_close(z_c, z_m, atol=1e-5, rtol=0)
    assert (z_c - z_m).abs().max() < 1e-5


def test_a_skipped_layer_is_not_called():
    vla = tiny_llama_vla()
    calls = count_layer_calls(vla.backbone)
    pixels, proprio, task_id = obs(2)
    tokens, positions, kpm = vla.assemble(
        vla.encode_vision(pixels), *vla.embed_text(task_id), proprio
    )
    gates = torch.tensor([[True, False, False], [True, True, False]])
    with torch.no_grad():
        run_backbone(vla.backbone, tokens, positions, kpm, layers=gates)
    assert calls == [[2], [1], []]  # layer 1 on one sample, layer 2 on none
    for c in calls:
        c.clear()
    routed = RoutedVLA(vla, routing=RoutingConfig(mode="layers", num_layers_skipped=1))
    out = step(routed, pixels, proprio, task_id)
    ran = out.layer_mask.sum(0).tolist()
    assert [sum(c) for c in calls] == ran and sum(ran) == 2 * 2  # 2 of 3 layers per sample


def test_the_llama_cost_model_matches_flop_counter_mode():
    cfg = llama_config(layers=2)
    backbone = LlamaBackbone(transformers.LlamaModel(cfg).eval())
    for s in (5, 12):
        h = torch.randn(1, s, cfg.hidden_size)
        angles = backbone.rope(torch.arange(s))
        with torch.no_grad():
            measured = measure_flops(backbone.blocks[0], h, angles, None)
        assert measured == int(llama_flops(cfg, torch.tensor([s]))[0]) > 0
    # a routed step's backbone FLOPs are the cost model's on the tokens and layers it ran
    vla = tiny_llama_vla()
    routed = RoutedVLA(vla, routing=RoutingConfig(mode="tokens+layers", keep_ratio=0.5))
    pixels, proprio, task_id = obs(1)
    dense = step(RoutedVLA(vla, routing=RoutingConfig(mode="dense")), pixels, proprio, task_id)
    out = step(routed, pixels, proprio, task_id)
    n_text = int(vla.instruction_lengths(task_id)[0])
    n_full = torch.tensor([vla.config.n_vision + n_text + 2])
    assert float(dense.flops) - float(out.flops) > 0
    dense_routed = RoutedVLA(vla, routing=RoutingConfig(mode="dense"))
    extra = routed._fixed_flops(None) - dense_routed._fixed_flops(None)
    backbone_dense = float(vla.backbone.block_flops(n_full)) * vla.config.n_layers
    kept = int(out.token_mask.sum())
    routed_backbone = float(vla.backbone.block_flops(n_full - vla.config.n_vision + kept))
    routed_backbone *= int(out.layer_mask.sum())
    assert float(dense.flops) - backbone_dense == pytest.approx(
        float(out.flops) - routed_backbone - extra, rel=1e-9
    )


def test_a_repeated_frame_hits_the_cache_and_runs_no_layer():
    vla = tiny_llama_vla()
    routed = RoutedVLA(vla, routing=RoutingConfig(mode="cache", tau_cache=0.0, cache_slots=2))
    pixels, proprio, task_id = obs(2)
    cache = CacheState.empty(2, slots=2, dim=vla.config.d_model)
    first = step(routed, pixels, proprio, task_id, cache)
    assert not first.hit.any() and first.request.all()
    calls = count_layer_calls(vla.backbone)
    second = step(routed, pixels, proprio, task_id, first.cache)
    assert second.hit.all() and calls == [[], [], []]
    assert torch.equal(second.z, first.z)
    assert (second.flops < first.flops).all()


def test_one_distillation_step_trains_the_router_alone():
    from tests.test_distill import frames

    vla = tiny_llama_vla()
    policy = RoutedVLAPolicy(vla, seed=0)
    opts = DistillOptions(batch_pairs=2)
    pairs = frames(4, vla.config).reshape(2, 2)
    before = {k: v.clone() for k, v in vla.state_dict().items()}
    loss, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and {"eps", "z"} <= set(stats)
    assert all(p.grad is None for p in vla.parameters())
    grads = [p.grad for p in policy.model.router.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    assert all(torch.equal(before[k], v) for k, v in vla.state_dict().items())


def test_fastv_style_pruning_runs_on_the_llama_score_row():
    vla = tiny_llama_vla()
    routing = RoutingConfig(method="fastv-style", mode="tokens", keep_ratio=0.5, fastv_layer=0)
    pixels, proprio, task_id = obs(2)
    out = step(RoutedVLA(vla, routing=routing), pixels, proprio, task_id)
    assert out.token_mask.sum(-1).tolist() == [8, 8]  # half of the 16 patches of a 32 px image
    assert (out.token_scores.amax(-1) == 1).all()
    dense = step(RoutedVLA(vla, routing=RoutingConfig(mode="dense")), pixels, proprio, task_id)
    assert (out.flops < dense.flops).all()
