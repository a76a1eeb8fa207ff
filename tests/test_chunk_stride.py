"""Chunk-stride: the dense teacher plans every K steps, its chunk runs open loop in between."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import ParallelEnv, TransformedEnv

from ac2vla_rl.models.action_head import shift_chunk
from ac2vla_rl.models.cache import CacheState
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import RoutingConfig
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.transforms import ActionContextTransform
from tests._mock_envs import SceneEnv
from tests.test_router import obs, tiny_teacher


def _steps(routed: RoutedVLA, td, n: int):
    b = td.batch_size[0]
    cache = CacheState.empty(b, routed.cache_slots, routed.config.d_model)
    zeros = torch.zeros(b, 1)
    outs = []
    for i in range(n):
        gen = torch.Generator().manual_seed(100 + i)
        out = routed.step(
            td["pixels"],
            td["proprio"],
            td["task_id"],
            prev_action=td["prev_action"],
            delta_norm=zeros,
            step_count=zeros,
            cache=cache,
            generator=gen,
        )
        outs.append(out)
        cache = out.cache
    return outs


def test_chunk_stride_plans_like_the_dense_teacher_and_replays_its_chunk_between():
    teacher = tiny_teacher()
    routed = RoutedVLA(teacher, method="chunk-stride", stride=3)
    td = obs(2)
    outs = _steps(routed, td, 7)
    dense = DenseVLAPolicy(teacher)
    dense_flops = dense._step_flops(td["task_id"]).reshape(-1)
    for i, out in enumerate(outs):
        plans = i % 3 == 0
        assert out.hit.reshape(-1).tolist() == [not plans] * 2
        if plans:  # the teacher's chunk for this observation and noise, its dense FLOPs
            gen = torch.Generator().manual_seed(100 + i)
            z = teacher.forward_z(td["pixels"], td["proprio"], td["task_id"])
            assert torch.equal(out.chunk, teacher.sample_actions(z, generator=gen))
            assert torch.allclose(out.flops.reshape(-1), dense_flops)
            assert out.token_mask.all() and out.layer_mask.all()
        else:  # the last plan's chunk, advanced by the steps since it: nothing ran
            last = outs[i - i % 3]
            lag = torch.full((2,), i % 3)
            assert torch.equal(out.chunk, shift_chunk(last.chunk, lag))
            assert (out.flops == 0).all()
            assert not out.token_mask.any() and not out.layer_mask.any()


def test_chunk_stride_runs_no_vision_backbone_or_head_between_plans(monkeypatch):
    teacher = tiny_teacher()
    routed = RoutedVLA(teacher, method="chunk-stride", stride=4)
    calls = {"vision": 0, "head": 0}
    encode, sample = teacher.encode_vision, teacher.sample_actions

    def counted(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)

        return wrapped

    monkeypatch.setattr(teacher, "encode_vision", counted("vision", encode))
    monkeypatch.setattr(teacher, "sample_actions", counted("head", sample))
    _steps(routed, obs(1), 8)
    assert calls == {"vision": 2, "head": 2}  # steps 0 and 4 only


def test_chunk_stride_one_is_dense_and_strides_beyond_the_chunk_are_refused():
    teacher = tiny_teacher()
    outs = _steps(RoutedVLA(teacher, method="chunk-stride", stride=1), obs(1), 3)
    assert not any(bool(o.hit.any()) for o in outs)
    n = teacher.config.chunk_len
    with pytest.raises(ValueError, match=f"stride must be in \\[1, {n}\\]"):
        RoutedVLA(teacher, method="chunk-stride", stride=n + 1)
    with pytest.raises(ValueError, match="stride must be an int >= 1"):
        RoutingConfig(method="chunk-stride", stride=0)


def _scene_env(length: int, slots: int, dim: int, chunk_shape: tuple[int, int]):
    from ac2vla_rl.transforms import CognitionCacheTransform

    env = TransformedEnv(SceneEnv([length], image_size=84))
    env.append_transform(ActionContextTransform.with_step_counter(env))
    env.append_transform(CognitionCacheTransform(slots, dim, chunk_shape=chunk_shape))
    return env


@pytest.mark.slow
def test_chunk_stride_state_resets_per_env_in_a_parallel_env_with_staggered_resets():
    policy = RoutedVLAPolicy(tiny_teacher(), method="chunk-stride", stride=2, seed=0)
    cache = (policy.model.cache_slots, policy.config.d_model, policy.config.chunk_shape)
    make = [functools.partial(_scene_env, n, *cache) for n in (3, 5)]
    env = ParallelEnv(2, make, mp_start_method="spawn")
    try:
        td = env.rollout(14, policy, break_when_any_done=False).squeeze(1)  # [2 envs, 14 steps]
    finally:
        env.close()
    step = td["step_count"][..., 0]
    reuse = td["route", "cache_hit"][..., 0]
    # every env plans on its episodes' first steps and every 2 steps after: the state is its own
    assert torch.equal(reuse, step % 2 != 0)
    assert (step == 0).sum() >= 6  # both envs reset mid-rollout, at different steps
    chunk, action = td["action_chunk"], td["action"]
    replayed = reuse[:, 1:]
    assert torch.allclose(action[:, 1:][replayed], chunk[:, :-1, 1].clamp(-1, 1)[replayed])


def test_evaluate_runs_chunk_stride_on_the_perturbed_suite_and_times_dense_beside_it(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    import evaluate

    argv = ["--method", "chunk-stride", "--stride", "4", "--tasks", "Lift", "--episodes", "1"]
    argv += ["--max-steps", "6", "--perturb", "steps=2-2,cm=5-5", "--out-dir", str(tmp_path)]
    res = evaluate.main(argv)["Lift"]
    assert res["cache_hit_rate"] == pytest.approx(4 / 6)  # plans on steps 0 and 4
    assert res["perturbed_episodes"] == 1
    # timed side by side (whether it is faster is the benchmarks' business, not a unit test's:
    # on a loaded machine 6 steps can go either way)
    assert res["reference_latency_ms"] > 0 and res["speedup"] > 0
    assert (tmp_path / "Lift_sighted_chunk-stride_routed_k4_perturbed.json").is_file()
    with pytest.raises(ValueError, match="accepted"):  # refused before anything runs
        evaluate.main(["--perturb", "steps=9-2", "--tasks", "Lift", "--out-dir", str(tmp_path)])
