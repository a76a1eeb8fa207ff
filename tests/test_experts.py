"""Tests of the scripted experts (ac2vla_rl.envs.experts)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from ac2vla_rl.envs import RobosuiteEnv, task_names
from ac2vla_rl.envs.experts import (
    NOISE_DIM,
    NOISE_KEY,
    PHASE_KEY,
    ExpertNoise,
    Phase,
    ScriptedExpert,
    _cube_yaw,
    _quat_to_mat,
    _rotvec,
    _rotz,
    _wrap,
    _yaw,
    make_expert_env,
)

torch.set_num_threads(1)


def _rollout(task: str, seed: int, *, noise: float = 0.0, expert_seed: int = 0):
    env = make_expert_env(task, seed=expert_seed, pixels=False)
    env.set_seed(seed)
    expert = ScriptedExpert(task, noise=noise, seed=expert_seed)
    return env.rollout(10_000, expert, break_when_any_done=True)


@pytest.mark.parametrize("task", task_names())
def test_expert_succeeds_on_seeded_wide_placements(task):
    for seed in (101, 202):
        td = _rollout(task, seed, noise=0.5)
        assert bool(td["next", "success"][-1]), f"{task} seed {seed} failed"
        assert bool(td["next", "terminated"][-1]) and not bool(td["next", "truncated"].any())


@pytest.mark.parametrize("task", task_names())
def test_phases_follow_the_task_script(task):
    phases = _rollout(task, 7)[PHASE_KEY].view(-1).tolist()
    seen = list(dict.fromkeys(Phase(p) for p in phases))  # first occurrences, in order
    expected = {
        "Lift": [Phase.APPROACH, Phase.DESCEND, Phase.GRASP, Phase.LIFT],
        "Stack": [Phase.APPROACH, Phase.DESCEND, Phase.GRASP, Phase.LIFT, Phase.MOVE],
        "PickPlaceCan": [Phase.APPROACH, Phase.DESCEND, Phase.GRASP, Phase.LIFT, Phase.MOVE],
        "Door": [Phase.APPROACH, Phase.DESCEND, Phase.GRASP, Phase.PULL],
    }[task]
    order = [p for p in seen if p in expected]
    assert order == expected
    if task in ("Stack", "PickPlaceCan"):
        assert {Phase.LOWER, Phase.RELEASE} <= set(seen)


def test_expert_keeps_no_state_between_calls():
    """Actions depend on the observation only: a fresh expert, or the same expert fed the
    observations in another order, acts the same."""
    td = _rollout("Stack", 3, noise=0.5)
    obs = td.select("object_state", "proprio", "task_id", NOISE_KEY)
    expert = ScriptedExpert("Stack", noise=0.5)
    forward = expert(obs.clone())["action"]
    perm = torch.randperm(obs.shape[0], generator=torch.Generator().manual_seed(0))
    shuffled = ScriptedExpert("Stack", noise=0.5)(obs[perm].clone())["action"]
    torch.testing.assert_close(shuffled, forward[perm], rtol=0, atol=0)
    torch.testing.assert_close(forward, td["action"], rtol=0, atol=0)


def test_expert_acts_on_batches_of_envs_and_any_batch_shape():
    td = _rollout("Lift", 5)
    obs = td.select("object_state", "proprio", "task_id")[:6]
    flat = ScriptedExpert("Lift")(obs.clone())
    grid = ScriptedExpert("Lift")(obs.clone().reshape(2, 3))
    assert grid["action"].shape == (2, 3, 7) and grid[PHASE_KEY].shape == (2, 3, 1)
    torch.testing.assert_close(grid["action"].reshape(6, 7), flat["action"])


def test_expert_drives_a_two_worker_parallel_env_through_resets():
    env = make_expert_env("Lift", seed=0, pixels=False, num_workers=2)
    try:
        env.set_seed(11)
        td = env.rollout(120, ScriptedExpert("Lift", noise=0.5), break_when_any_done=False)
    finally:
        env.close()
    assert td.shape == (2, 120)
    successes = td["next", "success"].squeeze(-1).sum(-1)
    # each worker finished several episodes (auto-reset) and every one was a success
    dones = td["next", "done"].squeeze(-1).sum(-1)
    assert (dones >= 2).all() and (successes == dones).all()
    # the per-episode noise changes at each reset of that worker only
    noise = td[NOISE_KEY]
    for w in range(2):
        ends = td["next", "done"][w].view(-1).nonzero().view(-1).tolist()
        first_end = ends[0]
        assert torch.equal(noise[w, 0], noise[w, first_end])
        assert not torch.equal(noise[w, first_end], noise[w, first_end + 1])


def test_noise_is_deterministic_and_differs_between_episodes_and_seeds():
    a = _rollout("Lift", 9, noise=1.0, expert_seed=1)
    b = _rollout("Lift", 9, noise=1.0, expert_seed=1)
    c = _rollout("Lift", 9, noise=1.0, expert_seed=2)
    torch.testing.assert_close(a["action"], b["action"], rtol=0, atol=0)
    assert a[NOISE_KEY].shape[-1] == NOISE_DIM
    assert not torch.equal(a[NOISE_KEY][0], c[NOISE_KEY][0])
    n = min(a.shape[0], c.shape[0])
    assert not torch.equal(a["action"][:n], c["action"][:n])
    d = _rollout("Lift", 10, noise=1.0, expert_seed=1)
    assert not torch.equal(a[NOISE_KEY][0], d[NOISE_KEY][0])
    zero = _rollout("Lift", 9, noise=0.0, expert_seed=1)
    assert not torch.equal(zero["action"][:5], a["action"][:5])


def test_gripper_faces_the_cube_sides_when_grasping():
    for seed in (1, 2, 3):
        td = _rollout("Lift", seed)
        phases = td[PHASE_KEY].view(-1)
        i = int((phases == Phase.GRASP).nonzero()[0])
        gripper = _yaw(_quat_to_mat(td["proprio"][i, 3:7].double().numpy()))
        cube = _yaw(_quat_to_mat(td["object_state"][i, 3:7].double().numpy()))
        assert abs(_wrap(gripper - cube, math.pi / 2)) < math.radians(6)


@settings(max_examples=200, deadline=None)
@given(
    cube=st.floats(-math.pi, math.pi),
    gripper=st.floats(-math.pi, math.pi),
)
def test_cube_yaw_is_face_aligned_and_the_smallest_turn(cube, gripper):
    quat = np.array([0.0, 0.0, math.sin(cube / 2), math.cos(cube / 2)])  # xyzw about z
    target = _cube_yaw(quat, gripper)
    assert abs(_wrap(target - cube, math.pi / 2)) < 1e-6
    assert abs(target - gripper) <= math.pi / 4 + 1e-6


@settings(max_examples=200, deadline=None)
@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    angle=st.floats(0.0, math.pi - 1e-3),
)
def test_rotvec_inverts_axis_angle(axis, angle):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    rot = _quat_to_mat(np.array([*(axis * s), c]))
    np.testing.assert_allclose(_rotvec(rot), axis * angle, atol=1e-6)
    np.testing.assert_allclose(
        _quat_to_mat(np.array([0, 0, math.sin(0.2), math.cos(0.2)])), _rotz(0.4), atol=1e-12
    )


def test_expert_noise_transform_keeps_noise_during_an_episode():
    env = make_expert_env("Door", seed=4, pixels=False)
    env.set_seed(0)
    td = env.rollout(5, ScriptedExpert("Door", noise=0.3, seed=4))
    assert (td[NOISE_KEY] == td[NOISE_KEY][0]).all()
    assert (td["next", NOISE_KEY] == td[NOISE_KEY][0]).all()
    assert isinstance(ScriptedExpert(noise=1.0, seed=4).noise_transform(), ExpertNoise)


def test_multi_task_expert_dispatches_on_task_id():
    obs = []
    for task in task_names():
        td = RobosuiteEnv(task, pixels=False).reset()
        obs.append(ScriptedExpert(None)(td.clone()))
        single = ScriptedExpert(task)(td.clone())
        torch.testing.assert_close(obs[-1]["action"], single["action"])


def test_bad_inputs_give_clear_errors():
    td = RobosuiteEnv("Lift", pixels=False).reset()
    with pytest.raises(ValueError, match="task 'Lift'"):
        ScriptedExpert("Door")(td.clone())
    with pytest.raises(KeyError, match="expert_noise"):
        ScriptedExpert("Lift", noise=0.5)(td.clone())
    with pytest.raises(ValueError, match="noise"):
        ScriptedExpert("Lift", noise=-1.0)
    with pytest.raises(KeyError, match="unknown task"):
        ScriptedExpert("Juggle")
    batch = TensorDict(
        {
            "proprio": torch.zeros(2, 9),
            "object_state": torch.zeros(2, 10),
            "task_id": torch.tensor([[0], [3]]),
        },
        [2],
    )
    with pytest.raises(ValueError, match="ScriptedExpert\\(None\\)"):
        ScriptedExpert("Lift")(batch)
