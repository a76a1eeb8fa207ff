"""RobosuiteEnv: specs, observations, seeding, termination, batching and input validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from ac2vla_rl.envs import (
    TASKS,
    RobosuiteEnv,
    RobosuiteWrapper,
    build_robosuite_env,
    get_task,
    make_env,
    task_names,
)

TASK_NAMES = ["Lift", "Stack", "PickPlaceCan", "Door"]


@pytest.fixture(scope="module")
def lift_env():
    env = RobosuiteEnv("Lift", image_size=32)
    yield env
    env.close()


@pytest.fixture(scope="module")
def lift_blind():
    env = RobosuiteEnv("Lift", pixels=False)
    yield env
    env.close()


def test_registry_has_the_four_tasks_with_unique_ids_and_instructions():
    assert set(TASK_NAMES) <= set(TASKS)
    ids = [spec.task_id for spec in TASKS.values()]
    assert len(set(ids)) == len(ids)
    assert task_names() == sorted(TASKS, key=lambda n: TASKS[n].task_id)
    for name in TASK_NAMES:
        spec = TASKS[name]
        assert get_task(spec.task_id) is spec and get_task(name) is spec
        assert isinstance(spec.instruction, str) and len(spec.instruction.split()) >= 2
    assert RobosuiteEnv.instruction_of(torch.tensor([0])) == "lift the red cube"


@pytest.mark.parametrize("task", TASK_NAMES)
def test_check_env_specs_passes_for_every_task(task):
    env = RobosuiteEnv(task, image_size=32)
    try:
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "pixels"].shape == (3, 3, 32, 32)
        assert td["next", "pixels"].dtype == torch.uint8
        assert td["proprio"].shape == (3, 9) and td["proprio"].dtype == torch.float32
        assert td["object_state"].dtype == torch.float32
        assert (td["task_id"] == TASKS[task].task_id).all()
        assert td["success"].dtype == torch.bool
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_check_env_specs_passes_batched_with_two_workers(task):
    env = RobosuiteEnv(task, image_size=32, num_workers=2)
    try:
        assert isinstance(env, ParallelEnv) and env.batch_size == (2,)
        check_env_specs(env)
        env.set_seed(3)
        td = env.rollout(4)
        assert td["next", "pixels"].shape == (2, 4, 3, 32, 32)
        # the two workers are seeded differently: different scenes
        assert not torch.equal(td["object_state"][0, 0], td["object_state"][1, 0])
    finally:
        env.close()


def test_make_env_builds_a_robosuite_env():
    env = make_env("Lift", pixels=False)
    assert isinstance(env, RobosuiteEnv)
    env.close()


def test_pixels_are_robosuites_image_flipped_right_side_up(lift_env):
    td = lift_env.reset()
    raw = lift_env._env._get_observations(force_update=True)["agentview_image"]  # HWC, upside-down
    expected = torch.from_numpy(np.ascontiguousarray(raw[::-1].transpose(2, 0, 1)))
    assert torch.equal(td["pixels"], expected)
    # right side up: agentview looks across the white table at the robot, so the bottom rows
    # (the near table edge) are brighter than the top rows (the robot and the far wall).
    img = td["pixels"].float().mean(0)
    assert img[-8:].mean() > img[:8].mean() + 40


def test_two_envs_in_one_process_render_their_own_scenes():
    # robosuite renders into whichever GL context is current; each env must use its own.
    a = RobosuiteEnv("Lift", image_size=32)
    b = RobosuiteEnv("Stack", image_size=32)
    try:
        a.set_seed(0)
        first = a.reset()["pixels"]
        b.reset()
        a.set_seed(0)
        again = a.reset()["pixels"]
        assert torch.equal(first, again)
        img = again.float().mean(0)
        assert img[-8:].mean() > img[:8].mean() + 40
    finally:
        a.close()
        b.close()


def test_steps_of_two_envs_in_turn_render_their_own_scenes_and_track_the_current_context():
    # the step makes the env's GL context current only when another one is current: stepping
    # two envs in turn must give env a the images it gives alone
    from ac2vla_rl.envs.rendering import gl_context_is_current

    actions = [torch.full((7,), 0.5 * (-1) ** i) for i in range(3)]
    a = RobosuiteEnv("Lift", image_size=32)
    b = RobosuiteEnv("Stack", image_size=32)
    try:
        a.set_seed(0)
        td = a.reset()
        alone = []
        for act in actions:
            td = a.step(td.set("action", act))["next"]
            alone.append(td["pixels"])
        a.set_seed(0)
        td_a = a.reset()
        td_b = b.reset()
        assert gl_context_is_current(b._render_ctx.gl_ctx)
        assert not gl_context_is_current(a._render_ctx.gl_ctx)
        for act, expected in zip(actions, alone, strict=True):
            td_a = a.step(td_a.set("action", act))["next"]
            assert gl_context_is_current(a._render_ctx.gl_ctx)
            assert torch.equal(td_a["pixels"], expected)
            td_b = b.step(td_b.set("action", act))["next"]
            assert gl_context_is_current(b._render_ctx.gl_ctx)
    finally:
        a.close()
        b.close()


def test_pixels_false_renders_nothing(lift_blind):
    td = lift_blind.reset()
    assert "pixels" not in td.keys()
    assert "pixels" not in lift_blind.observation_spec.keys()
    assert lift_blind._env.has_offscreen_renderer is False


def test_wrist_camera_adds_pixels_wrist():
    env = RobosuiteEnv("Lift", image_size=24, wrist_camera=True)
    try:
        td = env.reset()
        assert td["pixels_wrist"].shape == (3, 24, 24)
        assert not torch.equal(td["pixels_wrist"], td["pixels"])
        check_env_specs(env)
    finally:
        env.close()


def test_fast_render_turns_multisampling_and_reflections_off(lift_env):
    import mujoco

    sim = lift_env._env.sim
    assert sim.model.vis.quality.offsamples == 0
    assert sim._render_context_offscreen.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    lift_env.reset()  # soft resets keep the settings
    assert sim.model.vis.quality.offsamples == 0


def test_same_seed_gives_same_initial_poses_and_images(lift_env):
    lift_env.set_seed(123)
    a = lift_env.reset()
    lift_env.set_seed(123)
    b = lift_env.reset()
    assert torch.equal(a["object_state"], b["object_state"])
    assert torch.equal(a["pixels"], b["pixels"])
    other = RobosuiteEnv("Lift", image_size=32)
    try:
        other.set_seed(123)
        c = other.reset()
        assert torch.equal(a["object_state"], c["object_state"])
        assert torch.equal(a["pixels"], c["pixels"])
        # the same actions from the same state give the same frames
        actions = torch.rand(5, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
        for act in actions:
            a = lift_env.step(a.set("action", act))["next"]
            c = other.step(c.set("action", act))["next"]
        assert torch.equal(a["pixels"], c["pixels"])
    finally:
        other.close()
    lift_env.set_seed(124)
    d = lift_env.reset()
    assert not torch.equal(d["object_state"][:3], b["object_state"][:3])


def test_seeding_is_independent_of_numpys_global_rng(lift_blind):
    lift_blind.set_seed(7)
    a = lift_blind.reset()["object_state"]
    np.random.seed(999)
    lift_blind.set_seed(7)
    state = np.random.get_state()[1].copy()
    b = lift_blind.reset()["object_state"]
    assert torch.equal(a, b)
    assert np.array_equal(np.random.get_state()[1], state)  # the global RNG is left untouched


def test_wide_placement_spreads_objects_more_than_robosuites_default():
    spreads = {}
    for placement in ("default", "wide"):
        env = RobosuiteEnv("Lift", pixels=False, placement=placement)
        env.set_seed(0)
        xy = torch.stack([env.reset()["object_state"][:2] for _ in range(12)])
        spreads[placement] = (xy.max(0).values - xy.min(0).values).min().item()
        env.close()
    assert spreads["default"] <= 0.061
    assert spreads["wide"] > 2 * spreads["default"]


def test_horizon_truncates_without_terminating():
    env = RobosuiteEnv("Lift", pixels=False, horizon=4)
    try:
        td = env.rollout(10, break_when_any_done=True)
        assert td.shape == (4,)
        nxt = td["next"]
        assert nxt["truncated"][-1].item() and nxt["done"][-1].item()
        assert not nxt["terminated"].any()
        assert not nxt["done"][:-1].any()
    finally:
        env.close()


def _lift_cube_into_the_air(env: RobosuiteEnv) -> None:
    raw = env._env
    addr = raw.sim.model.get_joint_qpos_addr(raw.cube.joints[0])
    raw.sim.data.qpos[addr[0] + 2] += 0.25
    raw.sim.forward()


@pytest.mark.parametrize("terminate", [True, False])
def test_success_terminates_only_when_asked(terminate):
    env = RobosuiteEnv("Lift", pixels=False, terminate_on_success=terminate)
    try:
        td = env.reset()
        _lift_cube_into_the_air(env)
        nxt = env.step(td.set("action", torch.zeros(7)))["next"]
        assert nxt["success"].item()
        assert nxt["terminated"].item() is terminate
        assert nxt["done"].item() is terminate
        assert not nxt["truncated"].item()
    finally:
        env.close()


def test_control_freq_and_robot_are_settable():
    env = RobosuiteEnv("Lift", pixels=False, robot="UR5e", control_freq=10)
    try:
        assert env._env.control_freq == 10
        assert env._env.robots[0].name == "UR5e"
        check_env_specs(env)
    finally:
        env.close()


def test_wrapper_wraps_a_raw_robosuite_env_and_finds_its_task():
    raw = build_robosuite_env("Door", pixels=False, horizon=50)
    env = RobosuiteWrapper(raw, pixels=False)
    try:
        assert env.task.name == "Door" and env.horizon == 50
        check_env_specs(env)
    finally:
        env.close()


# -- bad input ------------------------------------------------------------------------------


def test_unknown_task_raises_key_error_listing_tasks():
    with pytest.raises(KeyError, match="registered tasks: Lift, Stack, PickPlaceCan, Door"):
        RobosuiteEnv("Jump", pixels=False)
    with pytest.raises(KeyError, match="unknown task_id 42"):
        RobosuiteEnv(42, pixels=False)


def test_unknown_robot_raises_value_error_listing_robots():
    with pytest.raises(ValueError, match=r"unknown robot 'R2D2'.*Panda"):
        RobosuiteEnv("Lift", robot="R2D2", pixels=False)


@pytest.mark.parametrize("size", [8, 1024, 64.5, "84"])
def test_image_size_out_of_range_raises_value_error(size):
    with pytest.raises(ValueError, match="image_size"):
        RobosuiteEnv("Lift", image_size=size)


def test_unknown_placement_and_bad_workers_raise_value_error():
    with pytest.raises(ValueError, match="unknown placement 'far'; accepted: wide, default"):
        RobosuiteEnv("Lift", placement="far", pixels=False)
    with pytest.raises(ValueError, match="num_workers"):
        RobosuiteEnv("Lift", pixels=False, num_workers=0)
    with pytest.raises(ValueError, match="horizon"):
        RobosuiteEnv("Lift", pixels=False, horizon=0)


@pytest.mark.parametrize(
    "action, message",
    [
        (torch.zeros(6), r"shape \(6,\); expected \(7,\)"),
        (torch.zeros(2, 7), r"shape \(2, 7\); expected \(7,\)"),
        (torch.zeros(7, dtype=torch.int64), "dtype torch.int64; expected a floating-point"),
        (torch.tensor([0.0] * 6 + [float("nan")]), "NaN or inf"),
        (torch.tensor([float("inf")] + [0.0] * 6), "NaN or inf"),
    ],
)
def test_bad_action_raises_value_error(lift_blind, action, message):
    td = lift_blind.reset()
    with pytest.raises(ValueError, match=message):
        lift_blind.step(td.set("action", action))


def test_missing_egl_gives_an_error_naming_what_to_install(monkeypatch):
    import robosuite

    def no_egl(*args, **kwargs):
        raise ImportError("Cannot initialize a EGL device display.")

    monkeypatch.setattr(robosuite, "make", no_egl)
    with pytest.raises(RuntimeError, match="apt-get install libegl1"):
        RobosuiteEnv("Lift")


def test_task_specs_pickle_for_spawned_workers():
    import pickle

    for spec in TASKS.values():
        clone = pickle.loads(pickle.dumps(spec))
        assert clone.name == spec.name and clone.instruction == spec.instruction


def test_reset_observation_has_every_object_sensor_filled():
    # robosuite leaves PickPlaceCan's can-to-gripper pose at zeros on its own reset observation
    env = RobosuiteEnv("PickPlaceCan", pixels=False)
    try:
        first = env.reset()["object_state"]
        raw = env._env._get_observations(force_update=True)["object-state"]
        assert torch.allclose(first, torch.as_tensor(raw, dtype=torch.float32))
        assert first[:7].abs().sum() > 0
    finally:
        env.close()
