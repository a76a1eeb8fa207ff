"""Refactors change no behaviour: the policies' outputs on a fixed observation sequence match
a fixture recorded before the routing-config refactor (issue 12): every mask, gate decision,
key, count and FLOP count exactly, and every float to float32 rounding (torch releases differ in
the last bits of their reductions: torch 2.15 moves some cached features by 1e-6 of 2.5).

The fixture ``tests/fixtures/routing_behaviour.pt`` holds a tiny random teacher's and router's
weights and configs, and, for the dense policy and every routed mode and method, the actions,
chunks, gates, route keys and cache states of a 6-step, 2-env sequence (cache states roll from
the policy's own ``("next", "cache")`` output, with repeated frames so that cache hits happen).

Regenerate it (only when a behaviour change is intended, and say so in the commit)::

    python tests/test_behaviour_fixture.py
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from ac2vla_rl.models import DenseVLA, VLAConfig
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

FIXTURE = Path(__file__).parent / "fixtures" / "routing_behaviour.pt"
STEPS, BATCH, SLOTS = 6, 2, 3
CACHE = ("z", "key", "valid", "age", "hits", "requests", "chunk")
OUT_KEYS = (
    "action",
    "action_chunk",
    ("gates", "cache"),
    ("gates", "tokens"),
    ("gates", "layers"),
    ("route", "cache_request"),
    ("route", "cache_hit"),
    ("route", "token_mask"),
    ("route", "layer_mask"),
    ("route", "flops"),
)
#: name -> (kind, options); "dense" is DenseVLAPolicy, the rest RoutedVLAPolicy keyword args
CASES: dict[str, tuple[str, dict]] = {
    "dense": ("dense", {}),
    "dense-ensemble": ("dense", {"ensemble": True}),
    "ac2-mode-dense": ("routed", {"mode": "dense"}),
    "ac2-routed-skip1": ("routed", {"mode": "routed", "num_layers_skipped": 1}),
    "ac2-routed-threshold": (
        "routed",
        {"mode": "routed", "layer_threshold": 0.985, "max_layers_skipped": 1},
    ),
    "ac2-layers-threshold": ("routed", {"mode": "layers", "layer_threshold": 0.983}),
    "ac2-cache": ("routed", {"mode": "cache", "tau_cache": 0.3}),
    "ac2-tokens": ("routed", {"mode": "tokens", "keep_ratio": 0.3}),
    "ac2-tokens-count": ("routed", {"mode": "tokens", "keep_ratio": 25}),
    "ac2-layers": ("routed", {"mode": "layers", "num_layers_skipped": 2}),
    "ac2-tokens+layers": ("routed", {"mode": "tokens+layers", "num_layers_skipped": 1}),
    "ac2-cache+tokens": ("routed", {"mode": "cache+tokens"}),
    "ac2-routed-ensemble": (
        "routed",
        {"mode": "routed", "num_layers_skipped": 1, "ensemble": True},
    ),
    "visual-only": ("visual-only", {"mode": "routed", "num_layers_skipped": 1}),
    "fastv-style": ("routed", {"mode": "tokens", "method": "fastv-style", "keep_ratio": 0.3}),
    "fastv-style-layer1": (
        "routed",
        {"mode": "routed", "method": "fastv-style", "fastv_layer": 1},
    ),
    "visual-similarity-cache": (
        "routed",
        {"mode": "routed", "method": "visual-similarity-cache", "similarity_bits": 6},
    ),
    "static-layer-drop": ("routed", {"mode": "layers", "method": "static-layer-drop"}),
    "static-layer-drop-given": (
        "routed",
        {"mode": "layers", "method": "static-layer-drop", "static_drop": [0, 2]},
    ),
}


def _models(state: dict | None = None):
    """The tiny teacher and the two routers (``state``: the fixture's weights, else new)."""
    if state is None:
        torch.manual_seed(0)
        cfg = VLAConfig(
            d_model=32, n_heads=2, n_layers=4, head_width=32, head_heads=2, text_encoder="hashed"
        )
        teacher = DenseVLA(cfg).eval()
        rc = RouterConfig(hidden=32, cache_bias_init=1.5, position_bias=False)  # as recorded
        router = ActionPriorRouter(cfg, rc)
        vis = ActionPriorRouter(
            cfg, RouterConfig.from_dict({**rc.to_dict(), "action_context": False})
        )
        with torch.no_grad():  # varied gates, some below the layer threshold
            for p in (*router.parameters(), *vis.parameters()):
                p.add_(torch.randn_like(p) * 0.05)
        return teacher, router, vis
    cfg = VLAConfig.from_dict(dict(state["teacher_config"]))
    teacher = DenseVLA(cfg, embed_text=False).eval()
    teacher.load_state_dict(state["teacher"])
    router = ActionPriorRouter(cfg, RouterConfig.from_dict(dict(state["router_config"])))
    router.load_state_dict(state["router"])
    vis = ActionPriorRouter(cfg, RouterConfig.from_dict(dict(state["visual_config"])))
    vis.load_state_dict(state["visual"])
    return teacher, router, vis


def _observations(cfg: VLAConfig) -> list[TensorDict]:
    """6 steps for 2 envs: env 0 holds still (same frame, zero action delta) at steps 1-3."""
    g = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (STEPS, BATCH, 3, 84, 84), generator=g, dtype=torch.uint8)
    frames[2, 0] = frames[1, 0]
    frames[3, 0] = frames[1, 0]
    frames[5, 1] = frames[4, 1]
    proprio = torch.randn(STEPS, BATCH, cfg.proprio_dim, generator=g)
    prev = torch.rand(STEPS, BATCH, cfg.action_dim, generator=g) * 2 - 1
    delta = torch.randn(STEPS, BATCH, cfg.action_dim, generator=g) * 0.2
    delta[0] = 0.0
    delta[1:4, 0] = 0.0
    delta[5, 1] = 0.0
    out = []
    for t in range(STEPS):
        out.append(
            TensorDict(
                {
                    "pixels": frames[t],
                    "proprio": proprio[t],
                    "task_id": torch.tensor([[0], [2]]),
                    "prev_action": prev[t],
                    "action_delta": delta[t],
                    "action_delta_norm": delta[t].norm(dim=-1, keepdim=True),
                    "step_count": torch.full((BATCH, 1), t, dtype=torch.long),
                    "is_init": torch.full((BATCH, 1), t == 0),
                },
                [BATCH],
            )
        )
    return out


def _empty_cache(d: int, chunk_shape: tuple[int, int] = (16, 7)) -> dict:
    z = torch.zeros
    return {
        "chunk": z(BATCH, SLOTS, *chunk_shape),
        "z": z(BATCH, SLOTS, d),
        "key": z(BATCH, SLOTS, 2, dtype=torch.long),
        "valid": z(BATCH, SLOTS, dtype=torch.bool),
        "age": z(BATCH, SLOTS, dtype=torch.long),
        "hits": z(BATCH, 1, dtype=torch.long),
        "requests": z(BATCH, 1, dtype=torch.long),
    }


def _policy(kind: str, options: dict, teacher, router, vis):
    if kind == "dense":
        return DenseVLAPolicy(teacher, seed=0, **options)
    r = vis if kind == "visual-only" else router
    if options.get("method") in ("fastv-style", "visual-similarity-cache", "static-layer-drop"):
        r = None
    opts = {"cache_slots": SLOTS, **options}
    if kind == "visual-only":
        opts["method"] = "visual-only"
    return RoutedVLAPolicy(teacher, r, seed=0, **opts)


def run_case(name: str, teacher, router, vis) -> dict[str, torch.Tensor]:
    """One case's outputs over the sequence, stacked over steps (keys joined with '/')."""
    kind, options = CASES[name]
    policy = _policy(kind, options, teacher, router, vis)
    cache = _empty_cache(teacher.config.d_model)
    rows: dict[str, list[torch.Tensor]] = {}
    for td in _observations(teacher.config):
        td = td.clone()
        for k, v in cache.items():
            td["cache", k] = v
        out = policy(td)
        keys = list(OUT_KEYS)
        if ("next", "cache", "z") in out.keys(True):
            cache = {k: out["next", "cache", k].clone() for k in CACHE}
            keys += [("next", "cache", k) for k in CACHE]
        for key in keys:
            name_ = key if isinstance(key, str) else "/".join(key)
            rows.setdefault(name_, []).append(out[key].clone())
    return {k: torch.stack(v) for k, v in rows.items()}


def record(path: Path = FIXTURE) -> None:
    teacher, router, vis = _models()
    data = {
        "teacher_config": teacher.config.to_dict(),
        "teacher": {k: v.clone() for k, v in teacher.state_dict().items()},
        "router_config": router.config.to_dict(),
        "router": {k: v.clone() for k, v in router.state_dict().items()},
        "visual_config": vis.config.to_dict(),
        "visual": {k: v.clone() for k, v in vis.state_dict().items()},
        "cases": {name: run_case(name, teacher, router, vis) for name in CASES},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(data, path)


@pytest.fixture(scope="module")
def fixture_state():
    return torch.load(FIXTURE, weights_only=True)


def test_fixture_exercises_hits_pruning_and_skipping(fixture_state):
    cases = fixture_state["cases"]
    assert cases["ac2-cache"]["route/cache_hit"].any()
    assert cases["visual-similarity-cache"]["route/cache_hit"].any()
    assert not cases["ac2-routed-threshold"]["route/layer_mask"].all()
    runs = cases["ac2-layers-threshold"]["route/layer_mask"].sum(-1)
    assert runs.min() < runs.max()  # the threshold decides, per sample
    assert (cases["ac2-tokens"]["route/token_mask"].sum(-1) == 30).all()
    assert (~cases["static-layer-drop-given"]["route/layer_mask"][..., [0, 2]]).all()


#: float outputs may differ from the fixture's by float32 rounding (another torch release)
FLOAT_TOL = {"rtol": 1e-5, "atol": 1e-5}


@pytest.mark.parametrize("name", sorted(CASES))
def test_outputs_match_the_recorded_fixture(fixture_state, name):
    teacher, router, vis = _models(fixture_state)
    got = run_case(name, teacher, router, vis)
    # the fixture predates the cache's chunk entry (the default hit_chunk "decode" never reads
    # it); every other output must be unchanged
    got.pop("next/cache/chunk", None)
    want = fixture_state["cases"][name]
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        assert got[key].dtype == value.dtype, key
        if value.dtype.is_floating_point and key != "route/flops":
            torch.testing.assert_close(got[key], value, **FLOAT_TOL, msg=f"{name}: {key} changed")
        else:
            assert torch.equal(got[key], value), f"{name}: {key} changed"


if __name__ == "__main__":
    record()
    print(f"wrote {FIXTURE}")
