"""Tests for ac2vla_rl.transforms (ActionContextTransform, CognitionCacheTransform)."""

from __future__ import annotations

import functools
import importlib

import pytest
import torch
from _mock_envs import VectorActionEnv, make_vector_env
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import (
    ContinuousActionVecMockEnv,
    CountingBatchedEnv,
    CountingEnv,
)

from ac2vla_rl.transforms import (
    CACHE_FIELDS,
    ActionContextTransform,
    CognitionCacheTransform,
    cache_hit_rate,
    find_step_counter,
    has_step_count,
    quantize_delta_norm,
)

CTX_KEYS = ("prev_action", "action_delta", "action_delta_norm")


# --------------------------------------------------------------------------- helpers
def context_env(base: TransformedEnv | VectorActionEnv, **kwargs) -> TransformedEnv:
    env = base if isinstance(base, TransformedEnv) else TransformedEnv(base)
    env.append_transform(ActionContextTransform.with_step_counter(env, **kwargs))
    return env


def episode_starts(data: TensorDictBase) -> torch.Tensor:
    """[*B, T] bool from the done flags only (independent of step_count)."""
    done = data["next", "done"].reshape(*data.batch_size, -1).any(-1)
    starts = torch.zeros_like(done)
    starts[..., 0] = True
    starts[..., 1:] = done[..., :-1]
    return starts


def reference_context(data: TensorDictBase, action_key="action"):
    """Reference prev_action / action_delta / norm computed by a plain Python loop."""
    action = data[action_key]
    nb = data.batch_dims  # time is the last batch dim
    a = action.movedim(nb - 1, 0)  # [T, *B', *A]
    starts = episode_starts(data).movedim(nb - 1, 0)  # [T, *B']
    dtype = action.dtype if action.dtype.is_floating_point else torch.get_default_dtype()
    prev = torch.zeros_like(a)
    delta = torch.zeros(a.shape, dtype=dtype)

    def right(mask, x):
        return mask.reshape(tuple(mask.shape) + (1,) * (x.ndim - mask.ndim))

    for t in range(1, a.shape[0]):
        ok1 = ~starts[t]
        prev[t] = torch.where(right(ok1, a[t]), a[t - 1], torch.zeros_like(a[t]))
        if t >= 2:
            ok2 = ok1 & ~starts[t - 1]
            d = a[t - 1].to(dtype) - a[t - 2].to(dtype)
            delta[t] = torch.where(right(ok2, d), d, torch.zeros_like(d))
    prev, delta = prev.movedim(0, nb - 1), delta.movedim(0, nb - 1)
    norm = torch.linalg.vector_norm(delta.reshape(*data.batch_size, -1), dim=-1, keepdim=True)
    return prev, delta, norm


def assert_context_correct(data: TensorDictBase, action_key="action") -> None:
    prev, delta, norm = reference_context(data, action_key)
    torch.testing.assert_close(data["prev_action"], prev, rtol=0, atol=0)
    torch.testing.assert_close(data["action_delta"], delta)
    torch.testing.assert_close(data["action_delta_norm"], norm)
    # the "next" entries hold the context of t+1: prev_action(t+1) == action(t)
    torch.testing.assert_close(data["next", "prev_action"], data[action_key], rtol=0, atol=0)
    assert data["action_delta_norm"].shape == (*data.batch_size, 1)


def assert_zero_at_starts(data: TensorDictBase) -> None:
    starts = episode_starts(data)
    assert starts.any()
    for key in CTX_KEYS:
        assert (data[key][starts] == 0).all(), key


# ---------------------------------------------------------- ActionContextTransform
def test_prev_action_equals_last_action_and_zero_at_episode_start_single_env():
    env = context_env(VectorActionEnv(4, action_shape=(3,)))
    r = env.rollout(11, break_when_any_done=False)
    assert r.batch_size == (11,)
    assert_context_correct(r)
    assert_zero_at_starts(r)
    # episodes of 4 steps: starts at t = 0, 4, 8
    assert episode_starts(r).nonzero().squeeze(-1).tolist() == [0, 4, 8]
    torch.testing.assert_close(r["prev_action"][1:4], r["action"][0:3])
    torch.testing.assert_close(r["action_delta"][2:4], r["action"][1:3] - r["action"][0:2])
    assert (r["action_delta"][:2] == 0).all()


def test_action_delta_zero_until_two_actions_exist():
    env = context_env(VectorActionEnv(10, action_shape=(2,)))
    td = env.reset()
    assert all((td[k] == 0).all() for k in CTX_KEYS)
    td = env.rand_step(td)
    nxt = td["next"]
    torch.testing.assert_close(nxt["prev_action"], td["action"])
    assert (nxt["action_delta"] == 0).all() and (nxt["action_delta_norm"] == 0).all()
    a0 = td["action"].clone()
    td = env.rand_step(env._step_mdp(td))
    nxt = td["next"]
    torch.testing.assert_close(nxt["action_delta"], td["action"] - a0)
    torch.testing.assert_close(
        nxt["action_delta_norm"], torch.linalg.vector_norm(td["action"] - a0, dim=-1, keepdim=True)
    )


def test_partial_reset_zeroes_only_the_env_that_resets():
    env = context_env(VectorActionEnv([2, 3, 5], action_shape=(3,), batch_size=[3]))
    r = env.rollout(12, break_when_any_done=False)
    assert r.batch_size == (3, 12)
    assert_context_correct(r)
    assert_zero_at_starts(r)
    # t=2: env 0 starts a new episode alone; envs 1 and 2 keep their context
    starts = episode_starts(r)
    assert starts[:, 2].tolist() == [True, False, False]
    assert (r["prev_action"][0, 2] == 0).all()
    torch.testing.assert_close(r["prev_action"][1:, 2], r["action"][1:, 1])
    torch.testing.assert_close(r["action_delta"][1:, 2], r["action"][1:, 1] - r["action"][1:, 0])
    assert (r["action_delta_norm"][1:, 2] > 0).all()


def test_leading_batch_dims_and_matrix_actions():
    env = context_env(VectorActionEnv([[1, 2], [3, 4]], action_shape=(2, 3), batch_size=[2, 2]))
    check_env_specs(env)
    r = env.rollout(9, break_when_any_done=False)
    assert r["prev_action"].shape == (2, 2, 9, 2, 3)
    assert r["action_delta_norm"].shape == (2, 2, 9, 1)
    assert_context_correct(r)
    assert_zero_at_starts(r)


def test_observation_and_state_specs_are_updated():
    env = context_env(VectorActionEnv(3, action_shape=(4,), batch_size=[2]))
    obs = env.full_observation_spec
    assert obs["prev_action"].shape == (2, 4) and obs["prev_action"].dtype == torch.float32
    assert obs["action_delta"].shape == (2, 4)
    assert obs["action_delta_norm"].shape == (2, 1)
    # prev_action is carried state: batched envs forward it to their workers
    assert "prev_action" in env.full_state_spec.keys()
    assert "action_delta" not in env.full_state_spec.keys()


def test_integer_and_bool_actions_give_float_delta():
    for dtype in (torch.int64, torch.bool):
        env = context_env(VectorActionEnv(5, action_shape=(3,), action_dtype=dtype))
        check_env_specs(env)
        r = env.rollout(8, break_when_any_done=False)
        assert r["prev_action"].dtype == dtype
        assert r["action_delta"].dtype == torch.float32
        assert_context_correct(r)


def test_torchrl_counting_batched_env_partial_resets():
    # torchrl's own mock: Binary int8 action, envs of the batch done at different times
    base = CountingBatchedEnv(max_steps=torch.tensor([1, 2, 4]), batch_size=[3])
    env = context_env(base)
    check_env_specs(env)
    r = env.rollout(10, break_when_any_done=False)
    assert episode_starts(r)[:, 1:].any()
    assert_context_correct(r)
    assert_zero_at_starts(r)


def test_torchrl_continuous_mock_env_break_when_done():
    env = context_env(ContinuousActionVecMockEnv())
    check_env_specs(env)
    r = env.rollout(6)
    assert_context_correct(r)


def test_stepcounter_after_the_transform_also_works():
    env = TransformedEnv(
        VectorActionEnv([2, 3], batch_size=[2]), Compose(ActionContextTransform(), StepCounter())
    )
    r = env.rollout(9, break_when_any_done=False)
    assert_context_correct(r)


def test_missing_step_counter_raises_helpful_error():
    env = TransformedEnv(VectorActionEnv(3), ActionContextTransform())
    td = env.reset()
    with pytest.raises(KeyError, match="StepCounter"):
        env.rand_step(td)


def test_with_step_counter_never_adds_a_second_counter():
    base = VectorActionEnv(3, batch_size=[2])
    t = ActionContextTransform.with_step_counter(base)
    assert isinstance(t, Compose) and isinstance(t[0], StepCounter)
    env = TransformedEnv(base, StepCounter(max_steps=10))
    assert find_step_counter(env) is env.transform
    assert find_step_counter(env, "other_count") is None
    t = ActionContextTransform.with_step_counter(env)
    assert isinstance(t, ActionContextTransform)
    with pytest.raises(ValueError, match="existing StepCounter"):
        ActionContextTransform.with_step_counter(env, max_steps=3)
    # a StepCounter inside the sub-envs of a batched env is detected through the specs
    serial = SerialEnv(2, functools.partial(make_vector_env, 3, context=True))
    assert find_step_counter(serial) is None and has_step_count(serial)
    env = TransformedEnv(serial, ActionContextTransform.with_step_counter(serial))
    assert isinstance(env.transform, ActionContextTransform)
    r = env.rollout(5, break_when_any_done=False)
    assert_context_correct(r)
    serial.close()


def test_check_env_specs_single_batched_serial_and_compose():
    envs = [
        context_env(VectorActionEnv(3, action_shape=(2,))),
        context_env(VectorActionEnv([1, 3], action_shape=(2,), batch_size=[2])),
        # serial of transformed
        SerialEnv(
            2, [functools.partial(make_vector_env, n, context=True, cache=(2, 2)) for n in (2, 3)]
        ),
        # transformed serial
        context_env(TransformedEnv(SerialEnv(2, functools.partial(make_vector_env, 3)))),
        # inside a Compose with both transforms
        TransformedEnv(
            VectorActionEnv(3, batch_size=[2]),
            Compose(StepCounter(), ActionContextTransform(), CognitionCacheTransform(3, 2)),
        ),
    ]
    for env in envs:
        check_env_specs(env)
        env.close()


def test_serial_of_transformed_envs_partial_resets():
    env = SerialEnv(
        3,
        [functools.partial(make_vector_env, n, action_shape=(2,), context=True) for n in (1, 2, 4)],
    )
    r = env.rollout(10, break_when_any_done=False)
    assert_context_correct(r)
    assert_zero_at_starts(r)
    env.close()


def test_transformed_serial_env_partial_resets():
    base = SerialEnv(
        3, [functools.partial(make_vector_env, n, action_shape=(2,)) for n in (1, 2, 4)]
    )
    env = context_env(TransformedEnv(base))
    r = env.rollout(10, break_when_any_done=False)
    assert_context_correct(r)
    assert_zero_at_starts(r)
    env.close()


def test_collector_with_serial_env_carries_context():
    env = SerialEnv(
        2, [functools.partial(make_vector_env, n, action_shape=(3,), context=True) for n in (2, 5)]
    )
    collector = Collector(env, policy=None, frames_per_batch=24, total_frames=24)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 1
    data = batches[0]
    assert data.batch_size == (2, 12)
    assert_context_correct(data)
    assert_zero_at_starts(data)


# ---------------------------------------------------------------- offline / buffers
def test_forward_without_env_reproduces_rollout_context():
    env = context_env(VectorActionEnv([2, 3, 5], action_shape=(2,), batch_size=[3]))
    r = env.rollout(12, break_when_any_done=False)
    stripped = r.exclude(*CTX_KEYS)
    out = ActionContextTransform(time_dim=-1)(stripped)
    for key in CTX_KEYS:
        torch.testing.assert_close(out[key], r[key])


def test_forward_without_history_needs_stored_values():
    td = TensorDict({"action": torch.ones(2, 3), "step_count": torch.tensor([[1], [2]])}, [2])
    with pytest.raises(KeyError, match="history outside"):
        ActionContextTransform()(td)
    # time_dim=-1: position 1 follows position 0, but a(-1) of position 0 is unknown
    with pytest.raises(KeyError, match="history outside"):
        ActionContextTransform(time_dim=-1)(td.clone())
    td["prev_action"] = torch.full((2, 3), 5.0)
    td["action_delta"] = torch.full((2, 3), 7.0)
    out = ActionContextTransform(time_dim=-1)(td.clone())
    # t=0 (step 1): prev_action is stored, the delta is zero (a single action exists)
    # t=1 (step 2): a(t-1) comes from the window, a(t-2) is unknown -> stored delta
    assert out["prev_action"].tolist() == [[5.0] * 3, [1.0] * 3]
    assert out["action_delta"].tolist() == [[0.0] * 3, [7.0] * 3]
    torch.testing.assert_close(out["action_delta_norm"], torch.tensor([[0.0], [7.0 * 3**0.5]]))


def test_replay_buffer_with_context_transform_on_sampled_data():
    env = context_env(VectorActionEnv([2, 4], action_shape=(3,), batch_size=[2]))
    r = env.rollout(8, break_when_any_done=False).reshape(-1)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(64), transform=ActionContextTransform(), batch_size=6
    )
    rb.extend(r)
    sample, info = rb.sample(return_info=True)
    assert sample.batch_size == (6,)
    # random transitions: history is not in the sample, so the stored context is kept
    idx = torch.as_tensor(info["index"])
    for key in CTX_KEYS:
        torch.testing.assert_close(sample[key], r[key][idx])
    # stored trajectories stripped of the context get it back from the transform
    rb2 = ReplayBuffer(storage=LazyTensorStorage(4), transform=ActionContextTransform(time_dim=-1))
    full = env.rollout(8, break_when_any_done=False)
    rb2.extend(full.exclude(*CTX_KEYS).unsqueeze(0))  # one stored item of shape [2, 8]
    out = rb2.sample(2)
    assert out.batch_size == (2, 2, 8)
    for i in range(2):
        for key in CTX_KEYS:
            torch.testing.assert_close(out[i][key], full[key])


def test_docstring_examples_run():
    import doctest

    from ac2vla_rl.transforms import action_context, cognition_cache

    for module in (action_context, cognition_cache):
        failed, attempted = doctest.testmod(module)
        assert attempted > 0 and failed == 0, module.__name__


def test_cache_transform_in_replay_buffer_and_without_env():
    t = CognitionCacheTransform(slots=3, feature_dim=2)
    td = t(TensorDict({"obs": torch.zeros(4, 1)}, [4]))
    assert td["cache", "z"].shape == (4, 3, 2) and td["cache", "key"].shape == (4, 3, 2)
    assert td["cache", "valid"].dtype == torch.bool and not td["cache", "valid"].any()
    # present entries are never overwritten
    td["cache", "hits"] += 3
    td = t(td)
    assert (td["cache", "hits"] == 3).all()
    rb = ReplayBuffer(storage=LazyTensorStorage(16), transform=t, batch_size=2)
    rb.extend(TensorDict({"obs": torch.zeros(4, 1)}, [4]))
    assert set(rb.sample()["cache"].keys()) == set(CACHE_FIELDS)


# --------------------------------------------------------------------------- hypothesis
@settings(max_examples=25, deadline=None)
@given(
    action_shape=st.sampled_from([(), (1,), (3,), (2, 3)]),
    batch=st.sampled_from([(), (1,), (3,), (2, 2)]),
    dtype=st.sampled_from([torch.float32, torch.float64, torch.int64]),
    data=st.data(),
)
def test_property_context_matches_reference_for_any_shape_and_reset_pattern(
    action_shape, batch, dtype, data
):
    n = int(torch.Size(batch).numel())
    lengths = data.draw(st.lists(st.integers(1, 5), min_size=n, max_size=n))
    lengths = torch.tensor(lengths).reshape(batch)
    env = context_env(
        VectorActionEnv(lengths, action_shape=action_shape, action_dtype=dtype, batch_size=batch)
    )
    r = env.rollout(data.draw(st.integers(2, 9)), break_when_any_done=False)
    assert r["prev_action"].shape == r["action"].shape
    assert_context_correct(r)
    assert_zero_at_starts(r)
    # offline recomputation agrees with the env
    out = ActionContextTransform(time_dim=-1)(r.exclude(*CTX_KEYS))
    for key in CTX_KEYS:
        torch.testing.assert_close(out[key], r[key])


@settings(max_examples=30, deadline=None)
@given(
    norms=st.lists(
        st.one_of(st.floats(-1.0, 10.0), st.sampled_from([float("nan"), float("inf")])),
        min_size=1,
    ),
    num_bins=st.integers(1, 16),
    max_norm=st.floats(0.1, 5.0),
)
def test_property_quantize_delta_norm_in_range_and_monotonic(norms, num_bins, max_norm):
    x = torch.tensor(sorted(v for v in norms if v == v), dtype=torch.float32)
    q = quantize_delta_norm(x, num_bins=num_bins, max_norm=max_norm)
    assert q.dtype == torch.int64 and q.shape == x.shape
    assert ((q >= 0) & (q < num_bins)).all()
    assert (q[1:] >= q[:-1]).all()
    qn = quantize_delta_norm(torch.tensor(norms), num_bins=num_bins, max_norm=max_norm)
    assert ((qn >= 0) & (qn < num_bins)).all()


def test_quantize_delta_norm_bins():
    x = torch.tensor([[0.0], [0.24], [0.25], [0.74], [1.0], [3.0], [float("nan")], [-1.0]])
    q = quantize_delta_norm(x, num_bins=4, max_norm=1.0)
    assert q.squeeze(-1).tolist() == [0, 0, 1, 2, 3, 3, 3, 0]
    with pytest.raises(ValueError):
        quantize_delta_norm(x, num_bins=0)
    with pytest.raises(ValueError):
        quantize_delta_norm(x, max_norm=0.0)


# ------------------------------------------------------------ CognitionCacheTransform
class CacheWritingPolicy(TensorDictModuleBase):
    """Writes one cache slot per step into ``("next", "cache", ...)`` (RNN style).

    Slot ``step_count % K`` gets ``z = 100 * episode_id + step_count``, ``key =
    (episode_id, step_count)``; every step counts one request, and one hit every
    other step. The input entries are never modified in place.
    """

    def __init__(self, action_spec, slots: int):
        super().__init__()
        self.action_spec = action_spec
        self.slots = slots
        keys = [("cache", k) for k in CACHE_FIELDS]
        self.in_keys = ["step_count", "episode_id", *keys]
        self.out_keys = ["action", *[("next", *k) for k in keys]]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set("action", self.action_spec.rand())
        cache = td.get("cache").clone()
        sc = td.get("step_count").squeeze(-1)
        slot = torch.nn.functional.one_hot(sc % self.slots, self.slots).bool()
        ep = td.get("episode_id").squeeze(-1)
        val = (100 * ep + sc).to(torch.float32)
        cache["z"] = torch.where(slot.unsqueeze(-1), val[..., None, None], cache["z"])
        keyv = torch.stack([ep, sc], -1)[..., None, :]
        cache["key"] = torch.where(slot.unsqueeze(-1), keyv, cache["key"])
        cache["age"] = torch.where(slot, 0, cache["age"] + cache["valid"].long())
        cache["valid"] = cache["valid"] | slot
        cache["requests"] = cache["requests"] + 1
        cache["hits"] = cache["hits"] + (sc % 2 == 1).long().unsqueeze(-1)
        td.set(("next", "cache"), cache)
        return td


def cache_env(lengths, batch, slots=3, dim=2, **kw) -> TransformedEnv:
    return TransformedEnv(
        VectorActionEnv(lengths, batch_size=batch, **kw),
        Compose(StepCounter(), CognitionCacheTransform(slots=slots, feature_dim=dim)),
    )


def assert_cache_carried_and_cleared(r: TensorDictBase, slots: int) -> None:
    starts = episode_starts(r)
    sc = r["step_count"].squeeze(-1)
    root, nxt = r["cache"], r["next", "cache"]
    # empty at every episode start (including partial resets)
    for name in CACHE_FIELDS:
        assert (root[name][starts] == 0).all(), name
    # within an episode, what the policy wrote at t-1 is visible at t
    cont = ~starts[..., 1:]
    assert cont.any()
    later, earlier = root[..., 1:][cont], nxt[..., :-1][cont]
    for name in CACHE_FIELDS:
        torch.testing.assert_close(later[name], earlier[name], rtol=0, atol=0)
    # the number of filled slots grows with the step index, capped at K
    assert (root["valid"].sum(-1) == sc.clamp(max=slots)).all()
    assert (root["requests"].squeeze(-1) == sc).all()
    # every filled slot belongs to the current episode: nothing survives a reset
    ep = r["episode_id"]
    key_ep = root["key"][..., 0]
    assert ((key_ep == ep) | ~root["valid"]).all()


def test_cache_entries_survive_steps_and_are_cleared_on_reset_of_their_env():
    env = cache_env([2, 3, 7], [3])
    policy = CacheWritingPolicy(env.action_spec, slots=3)
    r = env.rollout(14, policy, break_when_any_done=False)
    assert r["cache", "z"].shape == (3, 14, 3, 2)
    assert_cache_carried_and_cleared(r, slots=3)
    # t=2: env 0 resets alone, env 1 and env 2 keep their two entries
    assert episode_starts(r)[:, 2].tolist() == [True, False, False]
    assert r["cache", "valid"][:, 2].sum(-1).tolist() == [0, 2, 2]
    torch.testing.assert_close(r["cache", "z"][1:, 2], r["next", "cache", "z"][1:, 1])


def test_cache_state_through_serial_env_and_collector():
    make = [functools.partial(make_vector_env, n, context=True, cache=(2, 4)) for n in (2, 5)]
    env = SerialEnv(2, make)
    policy = CacheWritingPolicy(env.action_spec, slots=2)
    r = env.rollout(9, policy, break_when_any_done=False)
    assert_cache_carried_and_cleared(r, slots=2)
    assert_context_correct(r)
    collector = Collector(
        env,
        policy=CacheWritingPolicy(env.action_spec, slots=2),
        frames_per_batch=20,
        total_frames=20,
        auto_register_policy_transforms=False,
    )
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (2, 10)
    assert_cache_carried_and_cleared(data, slots=2)
    assert_context_correct(data)


def test_cache_transformed_serial_env_partial_reset():
    base = SerialEnv(2, [functools.partial(make_vector_env, n) for n in (2, 3)])
    env = TransformedEnv(
        base, Compose(StepCounter(), CognitionCacheTransform(slots=2, feature_dim=3))
    )
    check_env_specs(env)
    r = env.rollout(8, CacheWritingPolicy(env.action_spec, slots=2), break_when_any_done=False)
    assert_cache_carried_and_cleared(r, slots=2)
    env.close()


def test_cache_specs_dtypes_and_shapes():
    env = cache_env(3, [2], slots=4, dim=5)
    spec = env.full_observation_spec["cache"]
    expected = {
        "z": (torch.float32, (2, 4, 5)),
        "key": (torch.int64, (2, 4, 2)),
        "valid": (torch.bool, (2, 4)),
        "age": (torch.int64, (2, 4)),
        "hits": (torch.int64, (2, 1)),
        "requests": (torch.int64, (2, 1)),
    }
    for name, (dtype, shape) in expected.items():
        assert spec[name].dtype == dtype and spec[name].shape == shape, name
        assert env.full_state_spec["cache", name].shape == shape
    td = env.reset()
    assert all((td["cache", name] == 0).all() for name in CACHE_FIELDS)


def test_cache_running_hit_rate_statistics_are_plain_numbers():
    env = cache_env([2, 4], [2])
    cache_t = env.transform[1]
    r = env.rollout(9, CacheWritingPolicy(env.action_spec, slots=3), break_when_any_done=False)
    # expected totals: final hits/requests of every episode that ended in the rollout
    ended = r["next", "done"].squeeze(-1)
    hits = r["next", "cache", "hits"][..., 0][ended].sum().item()
    reqs = r["next", "cache", "requests"][..., 0][ended].sum().item()
    assert reqs > 0
    assert cache_t.total_hits == hits and cache_t.total_requests == reqs
    assert cache_t.episodes == int(ended.sum()) == 4 + 2
    assert isinstance(cache_t.total_hits, int) and isinstance(cache_t.running_hit_rate, float)
    assert cache_t.running_hit_rate == pytest.approx(hits / reqs)
    # no tensor state is held by the transform
    assert not any(isinstance(v, torch.Tensor) for v in vars(cache_t).values())
    assert list(cache_t.buffers()) == [] and list(cache_t.parameters()) == []
    last = r["next"][..., -1]
    rate = cache_t.hit_rate(last)
    assert rate.shape == (2, 1)
    torch.testing.assert_close(
        rate, last["cache", "hits"].float() / last["cache", "requests"].float()
    )
    assert cache_hit_rate(TensorDict({"cache": {"hits": [0], "requests": [0]}}), reduce=True) == 0
    cache_t.reset_stats()
    assert cache_t.total_hits == cache_t.total_requests == cache_t.episodes == 0


def test_cache_torchrl_counting_env():
    env = TransformedEnv(CountingEnv(max_steps=3), CognitionCacheTransform(slots=2, feature_dim=1))
    check_env_specs(env)
    r = env.rollout(4)
    assert r["cache", "z"].shape == (4, 2, 1)


# --------------------------------------------------------------------- parallel (spawn)
@pytest.mark.slow
def test_parallel_env_spawn_collector_context_and_cache():
    make = [
        functools.partial(make_vector_env, n, action_shape=(2,), context=True, cache=(2, 2))
        for n in (2, 3)
    ]
    env = ParallelEnv(2, make, mp_start_method="spawn")
    try:
        check_env_specs(env)
        policy = CacheWritingPolicy(env.action_spec, slots=2)
        collector = Collector(
            env,
            policy=policy,
            frames_per_batch=16,
            total_frames=16,
            auto_register_policy_transforms=False,
        )
        data = next(iter(collector))
        collector.shutdown()
        assert data.batch_size == (2, 8)
        assert_context_correct(data)
        assert_zero_at_starts(data)
        assert_cache_carried_and_cleared(data, slots=2)
    finally:
        if not env.is_closed:
            env.close()


# ----------------------------------------------------------------------- project env
def test_robosuite_lift_env_with_both_transforms():
    try:
        envs_mod = importlib.import_module("ac2vla_rl.envs")
        RobosuiteEnv = envs_mod.RobosuiteEnv
    except (ImportError, AttributeError) as err:
        pytest.skip(f"ac2vla_rl.envs.RobosuiteEnv not available yet: {err}")
    base = RobosuiteEnv("Lift", pixels=False)
    try:
        env = TransformedEnv(base)
        env.append_transform(ActionContextTransform.with_step_counter(env))
        env.append_transform(CognitionCacheTransform(slots=4, feature_dim=8))
        assert env.full_observation_spec["prev_action"].shape == (7,)
        check_env_specs(env)
        r = env.rollout(5, break_when_any_done=False)
        assert_context_correct(r)
        assert r["cache", "z"].shape == (5, 4, 8)
    finally:
        base.close()
