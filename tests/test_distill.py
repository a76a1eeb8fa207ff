"""Router distillation: the losses, the student's relaxations, gradients reaching only the router,
the gathering policy, kill/resume equality and data-parallel equality (issue 13)."""

from __future__ import annotations

import doctest
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config
from tensordict import TensorDict

from ac2vla_rl.distill import losses
from ac2vla_rl.distill.gather import (
    CACHE_AVAILABLE,
    CUE,
    Z_CACHED,
    Z_TEACHER,
    DAggerPolicy,
    make_replay_buffer,
)
from ac2vla_rl.distill.losses import (
    LossWeights,
    action_distill_loss,
    feature_distill_loss,
    layer_budget_loss,
    reuse_gate_loss,
    reuse_labels,
    temporal_loss,
    token_budget_loss,
    total_loss,
)
from ac2vla_rl.distill.student import keyweighted_z, relaxed_layer_alpha, student_forward
from ac2vla_rl.distill.trainer import DistillOptions, distill, train_step
from ac2vla_rl.models import DenseVLA, VLAConfig
from ac2vla_rl.models.cache import CacheState
from ac2vla_rl.models.compaction import topk_mask
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy

REPO = Path(__file__).resolve().parents[1]


def tiny_teacher(seed: int = 0) -> DenseVLA:
    torch.manual_seed(seed)
    teacher = DenseVLA(tiny_vla_config(image_size=32)).eval()
    with torch.no_grad():  # a non-zero head (it starts at zero), so actions depend on z
        for p in teacher.head.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return teacher


def frames(n: int, cfg: VLAConfig, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (n, 3, 32, 32), generator=g, dtype=torch.uint8),
            "proprio": torch.randn(n, 9, generator=g),
            "task_id": torch.randint(0, 4, (n, 1), generator=g),
            "prev_action": torch.rand(n, 7, generator=g) * 2 - 1,
            "step_count": torch.arange(n)[:, None],
            CUE: torch.rand(n, 12, generator=g),
            Z_TEACHER: torch.randn(n, cfg.d_model, generator=g),
            CACHE_AVAILABLE: torch.rand(n, 1, generator=g) < 0.5,
            Z_CACHED: torch.randn(n, cfg.d_model, generator=g),
            "episode": torch.arange(n) // 4,
        },
        [n],
    )


# -- the losses on hand-made inputs -------------------------------------------------------
def test_each_loss_has_its_hand_computed_value():
    assert action_distill_loss(torch.tensor([[1.0, 2.0]]), torch.zeros(1, 2)).item() == 2.5
    z = feature_distill_loss(torch.tensor([[1.0, 0.0]]), torch.tensor([[2.0, 0.0]]))
    assert z.item() == pytest.approx(0.25)  # ||(1,0) - (2,0)||^2 / ||(2,0)||^2
    assert token_budget_loss(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), 0.5).item() == 0.0625
    assert layer_budget_loss(torch.tensor([[1.0, 1.0, 0.0]]), 1.0).item() == pytest.approx(1 / 9)
    good = reuse_labels(torch.zeros(2, 3, 1), torch.tensor([[[0.01]] * 3, [[0.5]] * 3]), 0.05)
    assert good.tolist() == [[1.0], [0.0]]
    bce = reuse_gate_loss(torch.tensor([[0.5], [0.5]]), good)
    assert bce.item() == pytest.approx(math.log(2))
    temp = temporal_loss(
        {"tokens": torch.tensor([[1.0, 0.0]]), "cache": None}, {"tokens": torch.zeros(1, 2)}
    )
    assert temp.item() == 0.5
    terms = {"eps": torch.tensor(2.0), "temp": torch.tensor(1.0)}
    assert total_loss(terms, LossWeights(lambda_eps=0.5, lambda_temp=3.0)).item() == 4.0
    with pytest.raises(ValueError, match="unknown loss terms"):
        total_loss({"bogus": torch.tensor(1.0)}, LossWeights())


def test_gripper_turning_frames_weigh_more_in_the_distillation_terms():
    from ac2vla_rl.distill.losses import gripper_change_weights

    open_ = torch.tensor([[0.0, 1.0]] * 6)  # a chunk of 6 actions, gripper entry last
    closing = torch.tensor([[0.0, 1.0]] * 2 + [[0.0, -1.0]] * 4)
    late = torch.tensor([[0.0, 1.0]] * 5 + [[0.0, -1.0]])  # turns after the horizon of 4
    chunks = torch.stack((open_, closing, late))
    prev = torch.tensor([[0.0, 1.0]] * 3)
    w = gripper_change_weights(chunks, prev, 3.0)
    assert w.tolist() == [1.0, 4.0, 1.0]
    # weighted means: per-sample errors 1 and 4 weighted 1 and 3 -> (1 + 12) / 4
    eps = action_distill_loss(
        torch.tensor([[[1.0]], [[2.0]]]), torch.zeros(2, 1, 1), torch.tensor([1.0, 3.0])
    )
    assert eps.item() == pytest.approx(13 / 4)
    z = feature_distill_loss(
        torch.tensor([[1.0, 0.0], [0.0, 0.0]]),
        torch.tensor([[2.0, 0.0], [1.0, 0.0]]),
        torch.tensor([1.0, 3.0]),
    )
    assert z.item() == pytest.approx((0.25 + 3 * 1.0) / 4)
    with pytest.raises(ValueError, match="gain"):
        gripper_change_weights(chunks, prev, -1.0)


def test_losses_do_not_send_gradients_into_their_teacher_targets():
    s, t = torch.randn(2, 4, requires_grad=True), torch.randn(2, 4, requires_grad=True)
    (action_distill_loss(s, t) + feature_distill_loss(s, t)).backward()
    assert s.grad is not None and t.grad is None


@pytest.mark.parametrize(
    "name",
    ["eps", "z", "tokens", "layers", "reuse", "temp"],
)
def test_each_loss_term_reaches_the_router_and_only_the_router(name):
    teacher = tiny_teacher()
    policy = RoutedVLAPolicy(teacher, seed=0)
    opts = DistillOptions(
        batch_pairs=2,
        weights=LossWeights(
            **{
                f"lambda_{k}": float(k == name)
                for k in ("eps", "z", "tokens", "layers", "reuse", "temp")
            }
        ),
        reuse_tolerance=10.0,
    )
    pairs = frames(4, teacher.config).reshape(2, 2)
    loss, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    assert name in stats
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    grads = [p.grad for p in policy.model.router.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads), name


def test_training_leaves_the_teacher_bit_identical():
    teacher = tiny_teacher()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    policy = RoutedVLAPolicy(teacher, seed=0)
    router = policy.model.router
    opt = torch.optim.AdamW(router.parameters(), lr=1e-2)
    r0 = {k: v.clone() for k, v in router.state_dict().items()}
    opts = DistillOptions(batch_pairs=2)
    for step in range(3):
        pairs = frames(4, teacher.config, seed=step).reshape(2, 2)
        loss, _ = train_step(policy, pairs, opts, torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = teacher.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(not torch.equal(r0[k], v) for k, v in router.state_dict().items())


# -- the relaxations ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "weighting,prune_after", [("none", 0), ("cells", 0), ("cells", 1), ("none", 2)]
)
def test_hard_in_the_loop_forward_equals_the_routed_inference_forward(weighting, prune_after):
    from ac2vla_rl.distill.student import relaxed_token_weights

    torch.manual_seed(0)
    teacher = DenseVLA(tiny_vla_config(image_size=32)).double().eval()
    routing = RoutingConfig(
        keep_ratio=0.3, num_layers_skipped=1, token_weighting=weighting, prune_after=prune_after
    )
    routed = RoutedVLA(teacher, routing=routing)
    td = frames(3, teacher.config)
    V = teacher.encode_vision(td["pixels"]).double()
    E, mask = teacher.embed_text(td["task_id"])
    proprio = td["proprio"].double()
    scores = torch.rand(3, teacher.config.n_vision, dtype=torch.float64, requires_grad=True)
    probs = torch.rand(3, teacher.config.n_layers, dtype=torch.float64, requires_grad=True)
    keep = topk_mask(scores.detach(), 0.3)
    alpha = relaxed_layer_alpha(probs, routed.routing, "st")
    weights = relaxed_token_weights(scores, routing, "st")
    if weighting == "none":
        torch.testing.assert_close(weights, keep.double() + scores - scores.detach())
    else:  # kept keys weigh their cell sizes, which sum to the full token count
        assert float(weights.detach().sum(-1).min()) == teacher.config.n_vision
    z_train = keyweighted_z(teacher, V, E, mask, proprio, weights, alpha, prune_after)
    lmask = alpha.detach().bool()
    z_infer, _ = routed.backbone_z(V, E, mask, proprio, keep, lmask)
    torch.testing.assert_close(z_train, z_infer, atol=1e-10, rtol=0)
    # a weighted sum: the plain sum of a LayerNorm output with unit weights is a constant
    (z_train * torch.randn(z_train.shape, dtype=z_train.dtype)).sum().backward()
    assert scores.grad[~keep].abs().sum() > 0  # pruned tokens get a gradient too
    assert probs.grad.abs().sum() > 0


def test_relaxations_are_checked_and_scale_uses_soft_scaling():
    teacher = tiny_teacher()
    routed = RoutedVLA(teacher)
    td = frames(2, teacher.config)
    args = (
        td["pixels"],
        td["proprio"],
        td["task_id"],
        td["prev_action"],
        td["step_count"],
        td[CUE],
    )
    out = student_forward(routed, *args, token_relaxation="scale", layer_relaxation="soft")
    assert out.z.shape == (2, 32) and out.z.requires_grad
    with pytest.raises(ValueError, match="token relaxation"):
        student_forward(routed, *args, token_relaxation="hard")
    with pytest.raises(ValueError, match="no router"):
        student_forward(RoutedVLA(teacher, method="fastv-style"), *args)


# -- gathering and the buffer ----------------------------------------------------------------
def test_dagger_policy_labels_with_the_teacher_and_mixes_actions_per_episode():
    teacher = tiny_teacher()
    student = RoutedVLAPolicy(teacher, mode="tokens", seed=0)
    td = frames(2, teacher.config).exclude(CUE, Z_TEACHER, "episode")
    td["action_delta_norm"] = torch.zeros(2, 1)
    td["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    out = DAggerPolicy(student, beta=1.0, seed=0)(td.clone())
    z = teacher.forward_z(td["pixels"], td["proprio"], td["task_id"])
    torch.testing.assert_close(out[Z_TEACHER], z)
    assert out["distill", "teacher_acts"].all() and out[CUE].shape == (2, 12)
    assert not DAggerPolicy(student, beta=0.0)(td.clone())["distill", "teacher_acts"].any()
    with pytest.raises(ValueError, match="beta"):
        DAggerPolicy(student, beta=1.5)


def test_dagger_policy_records_the_students_cache_lookup():
    teacher = tiny_teacher()
    student = RoutedVLAPolicy(teacher, mode="cache", tau_cache=0.0, seed=0)
    td = frames(1, teacher.config).exclude(CUE, Z_TEACHER, CACHE_AVAILABLE, Z_CACHED, "episode")
    td["action_delta_norm"] = torch.zeros(1, 1)
    td["is_init"] = torch.ones(1, 1, dtype=torch.bool)
    names = ("z", "key", "valid", "age", "hits", "requests", "chunk")
    for name, value in zip(names, CacheState.empty(1, 4, 32), strict=True):
        td["cache", name] = value
    dagger = DAggerPolicy(student, beta=1.0, seed=0)
    first = dagger(td.clone())
    assert not first[CACHE_AVAILABLE].any() and not first[Z_CACHED].any()
    for name in names:
        td["cache", name] = first["next", "cache", name]
    td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
    second = dagger(td.clone())  # the same observation: its key is in the cache
    assert second[CACHE_AVAILABLE].all()
    torch.testing.assert_close(second[Z_CACHED], first["next", "cache", "z"][:, 0])


@pytest.mark.parametrize("cached", ["fresh", "far"])
def test_reuse_labels_judge_the_cached_feature_where_one_was_available(cached):
    teacher = tiny_teacher()
    policy = RoutedVLAPolicy(teacher, seed=0)
    pairs = frames(4, teacher.config).reshape(2, 2)
    pairs[CACHE_AVAILABLE] = torch.ones(2, 2, 1, dtype=torch.bool)
    # "fresh": the cached feature is the frame's own teacher feature (a perfect reuse);
    # "far": a feature far from it (the previous frame's fresh z is not what is judged)
    z_now = pairs[Z_TEACHER][:, 1]
    pairs[Z_CACHED] = torch.stack((z_now, z_now if cached == "fresh" else z_now + 50.0), 1)
    opts = DistillOptions(batch_pairs=2, reuse_tolerance=1e-4)
    _, stats = train_step(policy, pairs, opts, torch.Generator().manual_seed(0))
    assert stats["available"] == 1.0
    assert stats["good_reuse"] == (1.0 if cached == "fresh" else 0.0)


def test_replay_buffer_draws_consecutive_frames_of_one_episode():
    rb = make_replay_buffer(64, batch_pairs=8)
    data = frames(24, tiny_vla_config(image_size=32))
    rb.extend(data)
    torch.manual_seed(0)
    pairs = rb.sample().reshape(8, 2)
    assert (pairs["episode"][:, 0] == pairs["episode"][:, 1]).all()
    assert (pairs["step_count"][:, 1] == pairs["step_count"][:, 0] + 1).all()


def test_options_are_validated_with_clear_errors():
    with pytest.raises(ValueError, match="token_relaxation"):
        DistillOptions(token_relaxation="hard")
    with pytest.raises(ValueError, match="rounds"):
        DistillOptions(rounds=0)
    with pytest.raises(ValueError, match="no router to distil"):
        DistillOptions(routing=RoutingConfig(method="fastv-style"))
    assert DistillOptions(rounds=3, teacher_rounds=1, final_beta=0.0).beta(1) == 0.5


def test_docstring_examples_run():
    import ac2vla_rl.distill.gather as gather
    import ac2vla_rl.distill.report as report
    import ac2vla_rl.distill.student as student
    import ac2vla_rl.distill.trainer as trainer

    for mod in (losses, student, gather, trainer, report):
        result = doctest.testmod(mod)
        assert result.failed == 0 and result.attempted > 0, mod.__name__


# -- end to end on the real env, tiny configs ------------------------------------------------
def _tiny_run_options(tmp_path: Path, name: str, **kw) -> DistillOptions:
    teacher = tmp_path / "teacher.pt"
    if not teacher.exists():
        DenseVLAPolicy(tiny_teacher()).save_checkpoint(teacher)
    base = dict(
        teacher=str(teacher),
        out=str(tmp_path / name),
        rounds=2,
        frames_per_round=24,
        steps_per_round=4,
        batch_pairs=4,
        checkpoint_every=2,
        hidden=16,
        max_steps=12,
        progress=False,
    )
    base.update(kw)
    return DistillOptions(**base)


def _router_state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_router(tmp_path, monkeypatch):
    import ac2vla_rl.distill.trainer as trainer

    warnings.simplefilter("ignore", UserWarning)
    straight = distill(_tiny_run_options(tmp_path, "straight"))
    calls = {"n": 0}
    real_step = trainer.train_step

    def dying_step(*args, **kwargs):  # dies at step 7, after the step-6 checkpoint
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt("killed")
        return real_step(*args, **kwargs)

    monkeypatch.setattr(trainer, "train_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        distill(_tiny_run_options(tmp_path, "killed"))
    monkeypatch.setattr(trainer, "train_step", real_step)
    resumed = distill(_tiny_run_options(tmp_path, "killed"))
    assert resumed.history[-1]["step"] == straight.history[-1]["step"] == 8
    a = _router_state(Path(straight.out) / "router.pt")
    b = _router_state(Path(resumed.out) / "router.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in straight.history]
    # killed while gathering round 1: that round is gathered again with the same router
    real_gather = trainer.gather_round
    gathers = {"n": 0}

    def dying_gather(*args, **kwargs):
        gathers["n"] += 1
        if gathers["n"] == 2:
            raise KeyboardInterrupt("killed while gathering")
        return real_gather(*args, **kwargs)

    monkeypatch.setattr(trainer, "gather_round", dying_gather)
    with pytest.raises(KeyboardInterrupt):
        distill(_tiny_run_options(tmp_path, "killed_gather"))
    monkeypatch.setattr(trainer, "gather_round", real_gather)
    again = distill(_tiny_run_options(tmp_path, "killed_gather"))
    c = _router_state(Path(again.out) / "router.pt")
    assert all(torch.equal(a[k], c[k]) for k in a)


@pytest.mark.slow
def test_two_process_torchrun_equals_one_process(tmp_path):
    warnings.simplefilter("ignore", UserWarning)
    one = distill(_tiny_run_options(tmp_path, "one"))
    opts = _tiny_run_options(tmp_path, "two")
    flags = [
        "--teacher",
        opts.teacher,
        "--out",
        opts.out,
        "--rounds",
        "2",
        "--frames-per-round",
        "24",
        "--steps-per-round",
        "4",
        "--batch-pairs",
        "4",
        "--checkpoint-every",
        "2",
        "--hidden",
        "16",
        "--max-steps",
        "12",
        "--no-progress",
        "--eval-episodes",
        "0",
        "--no-record",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        str(REPO / "train" / "distill.py"),
        *flags,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    a = _router_state(Path(one.out) / "router.pt")
    b = _router_state(Path(opts.out) / "router.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)


@pytest.mark.slow
def test_two_gathering_workers_use_torchrls_multiprocess_collector(tmp_path):
    from tensordict import TensorDict

    warnings.simplefilter("ignore", UserWarning)
    opts = _tiny_run_options(tmp_path, "w2", workers=2, rounds=1, frames_per_round=40)
    distill(opts)
    data = TensorDict.load_memmap(Path(opts.out) / "rounds" / "round_000")
    assert data.shape == (40,)
    ep, step = data["episode"], data["step_count"].reshape(-1)
    new = torch.cat((torch.tensor([True]), ep[1:] != ep[:-1]))
    assert (step[~new] == step[torch.nonzero(~new).reshape(-1) - 1] + 1).all()  # contiguous
    assert len(set(ep.tolist())) == int(new.sum())  # one block per episode


@pytest.mark.slow
def test_distill_with_gathering_workers_exits_when_done(tmp_path):
    # TorchRL's shared-memory weight-sync scheme, left to its __del__ at interpreter exit,
    # deadlocked the process after a run with --workers 2 (gather_round now shuts it down)
    opts = _tiny_run_options(tmp_path, "exit", workers=2, rounds=1, frames_per_round=24)
    script = Path(__file__).resolve().parents[1] / "train" / "distill.py"
    cmd = [sys.executable, str(script), "--teacher", opts.teacher, "--out", opts.out]
    cmd += ["--rounds", "1", "--frames-per-round", "24", "--steps-per-round", "2"]
    cmd += ["--batch-pairs", "4", "--hidden", "16", "--max-steps", "12", "--workers", "2"]
    cmd += ["--eval-episodes", "0", "--no-record", "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (Path(opts.out) / "router.pt").exists()
