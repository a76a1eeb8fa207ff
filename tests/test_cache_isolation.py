"""Cache isolation: a cognition-cache hit only ever reuses what the same env wrote earlier in the
same episode, through TorchRL envs, batched envs with partial resets and collectors.

The envs (:class:`tests._mock_envs.SceneEnv`) show one image per episode and reuse images
across envs and episodes, so a cache entry that survived a reset, or crossed to another env,
would produce a hit; the routed policy requests reuse at every step (``tau_cache = 0``).
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, TransformedEnv

from ac2vla_rl.policy import RoutedVLAPolicy
from ac2vla_rl.transforms import ActionContextTransform
from tests._mock_envs import SceneEnv, make_scene_env
from tests.test_router import tiny_teacher


def assert_hits_stay_in_their_episode(td: TensorDictBase) -> dict[str, int]:
    """``td`` ``[B, T]``: consecutive steps of ``B`` envs (``scene`` numbers each env's
    episodes). Every hit comes after a write by the same env in the same episode, no step 0
    hits, and the valid slots never outnumber this episode's writes. Returns counts."""
    hit = td["route", "cache_hit"][..., 0]
    wrote = td["route", "cache_request"][..., 0] & ~hit
    scene, step = td["scene"][..., 0], td["step_count"][..., 0]
    valid = td["cache", "valid"].sum(-1)
    assert not hit[step == 0].any(), "a hit on the first step of an episode"
    writes = torch.zeros(hit.shape[0], dtype=torch.long)
    for t in range(hit.shape[1]):
        new = step[:, t] == 0 if t == 0 else scene[:, t] != scene[:, t - 1]
        writes = torch.where(new, torch.zeros_like(writes), writes)
        assert (valid[:, t] <= writes).all(), f"slots valid beyond this episode's writes at t={t}"
        assert not (hit[:, t] & (writes == 0)).any(), f"a hit with no write in its episode, t={t}"
        writes = writes + wrote[:, t].long()
    episodes = int(td["next", "done"].sum())
    return {"hits": int(hit.sum()), "episodes": episodes, "steps": hit.numel()}


@pytest.fixture(scope="module")
def scene_rollout() -> TensorDictBase:
    """14 steps of two ``SceneEnv``s (episodes of 3 and 5 steps) under a routed policy that
    requests reuse at every step."""
    pol = RoutedVLAPolicy(tiny_teacher(), mode="cache", tau_cache=0.0, seed=0)
    env = TransformedEnv(SceneEnv((3, 5)))
    env.append_transform(ActionContextTransform.with_step_counter(env))
    env.append_transform(pol.cache_transform())
    return env.rollout(14, pol, break_when_any_done=False)


@pytest.mark.reliability
def test_closed_loop_hits_stay_within_their_env_and_episode(scene_rollout):
    td = scene_rollout
    counts = assert_hits_stay_in_their_episode(td)
    assert counts["hits"] > 0
    hit, scene, step = td["route", "cache_hit"][..., 0], td["scene"][..., 0], td["step_count"]
    wrote = td["route", "cache_request"][..., 0] & ~hit
    # env 1 enters scene 2 at t=5, after env 0 cached scene 2 at t=3: still a miss
    t5 = int(((scene[1] == 2) & (step[1, :, 0] == 0)).nonzero()[0])
    assert t5 == 5 and bool(wrote[0, 3]) and not bool(hit[1, t5])


@pytest.mark.reliability
def test_the_check_catches_hits_across_a_reset_or_from_another_env(scene_rollout):
    td = scene_rollout
    assert_hits_stay_in_their_episode(td)
    step = td["step_count"][..., 0]
    leaked = td.clone()  # a hit on the first step of env 1's second episode
    leaked["route", "cache_hit"][1, int((step[1] == 0).nonzero()[1])] = True
    with pytest.raises(AssertionError, match="first step"):
        assert_hits_stay_in_their_episode(leaked)
    leaked = td.clone()  # a slot valid before this episode wrote anything
    leaked["cache", "valid"][0, 0, 0] = True
    with pytest.raises(AssertionError, match="beyond this episode's writes"):
        assert_hits_stay_in_their_episode(leaked)


@pytest.mark.reliability
@pytest.mark.slow
def test_a_thousand_episodes_with_random_partial_resets_never_hit_across_a_boundary():
    teacher = tiny_teacher(image_size=32)
    pol = RoutedVLAPolicy(teacher, mode="cache", tau_cache=0.0, seed=0)
    cache = (pol.model.cache_slots, pol.config.d_model, list(pol.config.chunk_shape))
    make = [
        functools.partial(
            make_scene_env, 2, max_length=6, images=3, image_size=32, seed=seed, cache=cache
        )
        for seed in (1, 2)
    ]
    env = ParallelEnv(2, make, mp_start_method="spawn")
    try:
        collector = Collector(
            env,
            policy=pol,
            frames_per_batch=4 * 100,
            total_frames=4 * 1100,
            auto_register_policy_transforms=False,
        )
        batches = []
        for batch in collector:
            batches.append(batch.reshape(4, -1))
            if sum(int(b["next", "done"].sum()) for b in batches) >= 1000:
                break
        collector.shutdown()
    finally:
        if not env.is_closed:
            env.close()
    counts = assert_hits_stay_in_their_episode(torch.cat(batches, dim=1))
    print(counts)
    assert counts["episodes"] >= 1000
    assert counts["hits"] > 0.2 * counts["steps"]  # reuse did happen within episodes
