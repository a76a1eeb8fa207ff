"""The token budget gate: a router head that gives a step every vision token (an addition to
the paper; ``RouterConfig(budget_gate=True)``, ``RoutingConfig.tau_full``)."""

from __future__ import annotations

import math

import pytest
import torch
from _tiny import tiny_vla_config
from tensordict import TensorDict

from ac2vla_rl.distill.losses import LossWeights, budget_gate_loss, budget_labels
from ac2vla_rl.distill.trainer import DistillOptions, train_step, trained_parameters
from ac2vla_rl.keys import ACTION_CHUNK, CACHE_HIT, FLOPS, LAYER_MASK, P_FULL, TOKEN_MASK
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models.cache import delta_proxy
from ac2vla_rl.models.compaction import keep_count
from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig, token_budget_gate
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy


def tiny_teacher(seed: int = 0, dtype: torch.dtype = torch.float32) -> DenseVLA:
    torch.manual_seed(seed)
    teacher = DenseVLA(tiny_vla_config())
    with torch.no_grad():  # a non-zero head, so actions depend on z
        for p in teacher.head.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return teacher.to(dtype).eval()


def obs(batch: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    delta = torch.randn(batch, 7, generator=g) * 0.1
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (batch, 3, 84, 84), generator=g, dtype=torch.uint8),
            "proprio": torch.randn(batch, 9, generator=g),
            "task_id": torch.randint(0, 4, (batch, 1), generator=g),
            "prev_action": torch.rand(batch, 7, generator=g) * 2 - 1,
            "action_delta": delta,
            "action_delta_norm": delta_proxy(delta),
            "step_count": torch.randint(0, 50, (batch, 1), generator=g),
        },
        [batch],
    )


def spread_budget_head(router: ActionPriorRouter, seed: int = 0) -> None:
    """A budget head whose p_full differs clearly between samples (around 0.5)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        w = router.budget_head.weight
        w.copy_(torch.randn(w.shape, generator=g).to(w.dtype) * 2.0)
        router.budget_head.bias.zero_()


def test_token_budget_gate_keeps_every_token_where_p_full_reaches_tau_and_counts_it():
    teacher = tiny_teacher()
    torch.manual_seed(1)
    base = RoutedVLAPolicy(
        teacher, mode="tokens", keep_ratio=0.4, router_config=RouterConfig(budget_gate=True), seed=0
    )
    router = base.model.router
    spread_budget_head(router)
    td = obs(6)
    p_full = base(td.clone())[P_FULL].reshape(-1)
    tau = float(p_full.median())
    full = p_full >= tau
    assert 0 < int(full.sum()) < 6  # a mixed batch: some samples escalate, some do not
    gated = RoutedVLAPolicy(teacher, router, base.model.routing, tau_full=tau, seed=0)
    everything = RoutedVLAPolicy(teacher, router, base.model.routing, keep_ratio=1.0, seed=0)
    top_k = RoutedVLAPolicy(teacher, router, base.model.routing, seed=0)
    out, pruned, dense = gated(td.clone()), top_k(td.clone()), everything(td.clone())
    kept = out[TOKEN_MASK].sum(-1)
    assert kept[full].eq(100).all() and kept[~full].eq(40).all()
    # an escalated sample runs exactly the all-token backbone, the others the 40-token one
    # (each policy is fresh with seed 0: the same DDIM noise, so equal z give equal chunks)
    torch.testing.assert_close(out[ACTION_CHUNK][full], dense[ACTION_CHUNK][full])
    torch.testing.assert_close(out[ACTION_CHUNK][~full], pruned[ACTION_CHUNK][~full])
    torch.testing.assert_close(out[FLOPS][full], dense[FLOPS][full])
    torch.testing.assert_close(out[FLOPS][~full], pruned[FLOPS][~full])
    # tau_full 1.0 (the default) never escalates, whatever p_full
    assert pruned[TOKEN_MASK].sum(-1).eq(40).all()


def test_token_budget_gate_decision_and_its_option_checks():
    assert token_budget_gate(torch.tensor([[0.9], [0.2]]), 0.5).tolist() == [True, False]
    assert token_budget_gate(torch.tensor([[1.0]]), 1.0).tolist() == [False]
    with pytest.raises(ValueError, match=r"tau_full must be in \[0, 1\]"):
        RoutingConfig(tau_full=1.5)
    teacher = tiny_teacher()
    with pytest.raises(ValueError, match="needs a router with a token budget gate"):
        RoutedVLAPolicy(teacher, tau_full=0.5)
    with pytest.raises(ValueError, match="needs prune_after 0"):
        RoutedVLAPolicy(
            teacher, tau_full=0.5, prune_after=1, router_config=RouterConfig(budget_gate=True)
        )
    with pytest.raises(ValueError, match="train_only 'budget' needs budget_gate"):
        DistillOptions(train_only="budget")
    with pytest.raises(ValueError, match="accepted: all, budget"):
        DistillOptions(train_only="tokens")


def test_add_budget_gate_keeps_the_other_weights_and_travels_with_the_checkpoint(tmp_path):
    teacher = tiny_teacher()
    policy = RoutedVLAPolicy(teacher, mode="tokens", seed=0)
    router = policy.model.router
    before = {k: v.clone() for k, v in router.state_dict().items()}
    router.add_budget_gate()
    policy.model.router_config = router.config
    after = router.state_dict()
    assert set(after) - set(before) == {"budget_head.weight", "budget_head.bias"}
    assert all(torch.equal(before[k], after[k]) for k in before)
    out = policy(obs(2))
    # at its initial bias no step asks for every token
    assert (out[P_FULL] < 0.05).all()
    spread_budget_head(router)
    tpath, rpath = tmp_path / "dense.pt", tmp_path / "router.pt"
    DenseVLAPolicy(teacher).save_checkpoint(tpath)
    policy.save_router(rpath)
    back = RoutedVLAPolicy.from_checkpoint(tpath, rpath, tau_full=0.5, seed=0)
    assert back.model.router.config.budget_gate and back.routing.tau_full == 0.5
    for name, value in router.state_dict().items():
        assert torch.equal(back.model.router.state_dict()[name], value), name


def test_budget_labels_and_loss_have_their_hand_computed_values():
    z = torch.tensor([[2.0, 0.0], [2.0, 0.0]])
    pruned = torch.tensor([[1.9, 0.0], [1.0, 0.0]])  # relative errors 0.0025 and 0.25
    labels = budget_labels(pruned, z, 0.02)
    assert labels.tolist() == [[0.0], [1.0]]
    loss = budget_gate_loss(torch.tensor([[0.5], [0.5]]), labels)
    assert loss.item() == pytest.approx(math.log(2))
    loss = budget_gate_loss(torch.tensor([[0.2], [0.9]]), labels)
    assert loss.item() == pytest.approx(-(math.log(0.8) + math.log(0.9)) / 2)


@pytest.mark.parametrize("train_only", ["all", "budget"])
def test_the_budget_term_trains_the_budget_head_and_train_only_freezes_the_rest(train_only):
    from tests.test_distill import frames
    from tests.test_distill import tiny_teacher as distill_teacher

    teacher = distill_teacher()
    policy = RoutedVLAPolicy(teacher, seed=0, router_config=RouterConfig(budget_gate=True))
    router = policy.model.router
    only_full = LossWeights(**{k: float(k == "lambda_full") for k in LossWeights().to_dict()})
    opts = DistillOptions(batch_pairs=2, weights=only_full, budget_gate=True, train_only=train_only)
    params = trained_parameters(router, train_only)
    pairs = frames(4, teacher.config).reshape(2, 2)
    loss, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    assert "full" in stats and 0.0 <= stats["needs_full"] <= 1.0
    # the random teacher features are far from the pruned ones: every frame needs all tokens
    assert stats["needs_full"] == 1.0
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    head = set(map(id, router.budget_head.parameters()))
    assert all(
        p.grad is not None and float(p.grad.abs().sum()) > 0
        for p in router.budget_head.parameters()
    )
    others = [p for p in router.parameters() if id(p) not in head]
    if train_only == "budget":
        assert {id(p) for p in params} == head
        assert all(p.grad is None and not p.requires_grad for p in others)
    else:
        assert len(params) == len(list(router.parameters()))
        # the BCE reaches the shared condition c through the head
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in others)


def test_compiled_policy_with_the_budget_gate_equals_eager_in_float64(dynamo_only):
    # the compiled path's routing logic with the budget gate (its kernels: tests/test_compiled.py)
    from tests.test_compiled import frames as compiled_frames
    from tests.test_compiled import rollout, teacher

    def make(compile):
        torch.manual_seed(1)
        pol = RoutedVLAPolicy(
            teacher(),
            seed=0,
            compile=compile,
            mode="routed",
            cache_max_age=2,
            hit_chunk="stored",
            token_weighting="cells",
            tau_full=0.5,
            router_config=RouterConfig(budget_gate=True),
        ).double()
        spread_budget_head(pol.model.router)
        return pol

    probe, eager, fast = make(False), make(False), make(True)
    steps = compiled_frames(8, 3, pool=5)
    p_full = torch.cat([o[P_FULL].reshape(-1) for o in rollout(probe, steps)])
    # a threshold that splits the steps, halfway between two of their values, so that a
    # one-ulp difference of the compiled path cannot flip a step (options change in place)
    values = p_full.unique()
    middle = len(values) // 2
    for pol in (eager, fast):
        pol.model.routing.tau_full = float(values[middle - 1 : middle + 1].mean())
    outs_e, outs_f = rollout(eager, steps), rollout(fast, steps)
    n_v = eager.model.config.n_vision
    k = keep_count(n_v, 0.4)
    counts = set()
    for a, b in zip(outs_e, outs_f, strict=True):
        for key in (CACHE_HIT, TOKEN_MASK, LAYER_MASK):
            assert torch.equal(a[key], b[key]), key
        assert (a[ACTION_CHUNK] - b[ACTION_CHUNK]).abs().max() < 1e-9
        miss = ~a[CACHE_HIT].reshape(-1)
        counts.add(tuple(sorted(set(a[TOKEN_MASK][miss].sum(-1).tolist()))))
    # the rollout saw missed steps with every token, with the top-k, and both in one batch
    assert any(n_v in c for c in counts) and any(k in c for c in counts)
    assert any(len(c) == 2 for c in counts)
