"""The perturbed suite (ac2vla_rl.envs.perturbation): a seeded mid-episode object displacement."""

from __future__ import annotations

import doctest
import importlib.util
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import ac2vla_rl.envs.perturbation as perturbation_module
from ac2vla_rl.envs import (
    DEFAULT_PERTURBATIONS,
    Perturbation,
    RobosuiteEnv,
    make_env,
    resolve_perturbation,
)
from ac2vla_rl.envs.experts import ScriptedExpert
from ac2vla_rl.envs.perturbation import DOOR_AREA, STACK_MIN_SEPARATION

REPO = Path(__file__).resolve().parents[1]
TASK_NAMES = ["Lift", "Stack", "PickPlaceCan", "Door"]
#: the moved object's reference point in object_state: the cube, cube B, the can, the handle
OBJECT = {"Lift": slice(0, 3), "Stack": slice(7, 10), "PickPlaceCan": slice(7, 10), "Door": (3, 6)}


def _object(state: torch.Tensor, task: str) -> np.ndarray:
    idx = OBJECT[task]
    sl = idx if isinstance(idx, slice) else slice(*idx)
    return state[..., sl].numpy().astype(np.float64)


def _still(td: TensorDict) -> TensorDict:
    """A policy holding the arm still (zero OSC deltas), so only the disturbance moves things."""
    return td.set("action", torch.zeros(7))


def _rollout(env: RobosuiteEnv, seed: int, steps: int, policy=_still) -> TensorDict:
    """One seeded episode of up to ``steps`` steps (``env.last_perturbation`` is its event)."""
    env.set_seed(seed)
    return env.rollout(steps, policy, break_when_any_done=True)


# --------------------------------------------------------------------------------------------
# resolve_perturbation
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("steps=8-25,cm=4-8", Perturbation((8, 25), (0.04, 0.08))),
        (" steps = 3 - 5 , cm = 2.5 - 6 ", Perturbation((3, 5), (0.025, 0.06))),
        ("cm=5", Perturbation(DEFAULT_PERTURBATIONS["Lift"].window, (0.05, 0.05))),
        ("steps=12", Perturbation((12, 12), DEFAULT_PERTURBATIONS["Lift"].distance)),
        ("STEPS=1-2,CM=1-2", Perturbation((1, 2), (0.01, 0.02))),
        ("default", DEFAULT_PERTURBATIONS["Lift"]),
        ("none", None),
        ("None", None),
        (None, None),
        ({"window": (4, 9)}, Perturbation((4, 9), DEFAULT_PERTURBATIONS["Lift"].distance)),
        ({"window": [1, 2], "distance": [0.01, 0.02]}, Perturbation((1, 2), (0.01, 0.02))),
    ],
)
def test_resolve_perturbation_reads_every_accepted_form(spec, expected):
    assert resolve_perturbation("Lift", spec) == expected
    assert resolve_perturbation(0, spec) == expected  # a task id too


def test_a_perturbation_spec_string_reads_back_as_itself():
    for task, p in DEFAULT_PERTURBATIONS.items():
        assert resolve_perturbation(task, p.spec_string()) == p
        assert resolve_perturbation(task, p) is p


@pytest.mark.reliability
@pytest.mark.parametrize(
    "spec",
    [
        "steps=9-3",
        "steps=1.5-3",
        "steps=-1-3",
        "cm=0",
        "cm=8-4",
        "cm=30",
        "steps=4-8;cm=2",
        "steps=4-8,steps=5-6",
        "speed=3",
        "sometimes",
        "",
        5,
        0.05,
        ("steps", 3),
        {"window": (1, 2), "bogus": 1},
        {"window": (2, 1)},
        {"distance": "far"},
    ],
)
def test_resolve_perturbation_rejects_bad_input_saying_what_is_accepted(spec):
    with pytest.raises(ValueError, match="accepted"):
        resolve_perturbation("Lift", spec)


@pytest.mark.reliability
def test_perturbation_validates_its_fields_and_an_unknown_task_is_a_key_error():
    for window in [(5, 2), (-1, 2), (1.0, 2), (True, 2), (1,), "1-2"]:
        with pytest.raises(ValueError, match="accepted: \\(start, end\\) control steps"):
            Perturbation(window)
    for distance in [(0.0, 0.1), (0.1, 0.05), (0.01, 0.5), (math.nan, 0.1), (0.1,)]:
        with pytest.raises(ValueError, match="accepted: \\(lo, hi\\) metres"):
            Perturbation((1, 2), distance)
    with pytest.raises(KeyError, match="registered tasks"):
        resolve_perturbation("Juggle", "default")
    with pytest.raises(ValueError, match="accepted"):
        RobosuiteEnv("Lift", pixels=False, perturb="steps=5-1")
    with pytest.raises(ValueError, match="accepted"):  # checked before any worker starts
        RobosuiteEnv("Lift", pixels=False, perturb="cm=99", num_workers=2)


def test_every_task_has_a_default_and_the_module_doctests_pass():
    assert set(DEFAULT_PERTURBATIONS) == set(TASK_NAMES)
    for p in DEFAULT_PERTURBATIONS.values():
        assert 0 < p.window[0] <= p.window[1] and 0 < p.distance[0] <= p.distance[1]
    result = doctest.testmod(perturbation_module)
    assert result.attempted > 0 and result.failed == 0


# --------------------------------------------------------------------------------------------
# the env
# --------------------------------------------------------------------------------------------
def test_standard_env_has_no_perturbed_key():
    env = RobosuiteEnv("Lift", pixels=False)
    try:
        assert env.perturbation is None and env.last_perturbation is None
        assert "perturbed" not in env.observation_spec.keys()
        td = _rollout(env, 0, 2)
        assert "perturbed" not in td.keys() and "perturbed" not in td["next"].keys()
        assert env.last_perturbation is None
    finally:
        env.close()
    env = RobosuiteEnv("Lift", pixels=False, perturb="none")
    try:
        assert "perturbed" not in env.reset().keys()
    finally:
        env.close()


def test_check_env_specs_passes_on_a_perturbed_env():
    env = make_env("Lift", pixels=False, perturb="steps=1-2,cm=4-8")
    try:
        spec = env.observation_spec["perturbed"]
        assert spec.shape == (1,) and spec.dtype == torch.bool
        check_env_specs(env)
        td = _rollout(env, 0, 4)
        assert td["next", "perturbed"].dtype == torch.bool
        assert td["next", "perturbed"].shape == (4, 1)
        assert not td["perturbed"][0].item()  # the reset output
    finally:
        env.close()


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan", "Door"])
def test_initial_observation_with_perturb_equals_the_one_without(task):
    plain = RobosuiteEnv(task, pixels=False)
    perturbed = RobosuiteEnv(task, pixels=False, perturb="default")
    try:
        for env in (plain, perturbed):
            env.set_seed(123)
        for _ in range(3):  # consecutive resets draw the same scenes too
            a, b = plain.reset(), perturbed.reset()
            assert set(b.keys()) - set(a.keys()) == {"perturbed"}
            assert not b["perturbed"].any()
            for key in a.keys():
                assert torch.equal(a[key], b[key]), key
    finally:
        plain.close()
        perturbed.close()


@pytest.mark.reliability
def test_the_perturbation_is_deterministic_under_a_seed():
    env = RobosuiteEnv("Stack", pixels=False, perturb="steps=5-15,cm=3-9")
    expert = ScriptedExpert("Stack")
    try:
        runs = []
        for _ in range(2):
            td = _rollout(env, 7, 25, expert)
            runs.append((td, env.last_perturbation))
        (td0, e0), (td1, e1) = runs
        assert e0.applied and e1.applied
        assert (e0.step, e0.distance, e0.angle) == (e1.step, e1.distance, e1.angle)
        np.testing.assert_array_equal(e0.displacement, e1.displacement)
        assert torch.equal(td0["next", "object_state"], td1["next", "object_state"])
        assert torch.equal(td0["next", "perturbed"], td1["next", "perturbed"])
        td2 = _rollout(env, 8, 25, expert)  # another seed: another draw
        assert (env.last_perturbation.step, env.last_perturbation.distance) != (
            e0.step,
            e0.distance,
        )
        assert not torch.equal(td0["next", "object_state"], td2["next", "object_state"])
    finally:
        env.close()


def test_it_happens_once_inside_its_window_and_perturbed_marks_that_step():
    env = RobosuiteEnv("Lift", pixels=False, perturb="steps=3-9,cm=4-8")
    try:
        steps = set()
        for seed in range(6):
            td = _rollout(env, seed, 14)
            event = env.last_perturbation
            assert event.applied and event.kind == "table"
            assert 3 <= event.step <= 9
            flags = td["next", "perturbed"].reshape(-1)
            assert flags.nonzero().reshape(-1).tolist() == [event.step]
            assert not td["perturbed"][0].any()  # reset output
            # the cube jumps on that step's output, and only there
            cube = _object(td["next", "object_state"], "Lift")
            jumps = np.linalg.norm(np.diff(cube, axis=0), axis=-1)
            assert np.argmax(jumps) + 1 == event.step and jumps.max() > 0.03
            steps.add(event.step)
        assert len(steps) > 1  # the step is drawn, not fixed
    finally:
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_it_moves_the_object_by_the_stated_distance(task):
    env = RobosuiteEnv(task, pixels=False, perturb="steps=6-8,cm=4-8")
    try:
        for seed in (0, 1):
            td = _rollout(env, seed, 10)
            event = env.last_perturbation
            assert event.applied, event.reason
            assert event.kind == {"Lift": "table", "Stack": "table", "PickPlaceCan": "bin"}.get(
                task, "frame"
            )
            assert 0.04 <= event.distance <= 0.08
            # the step's input observation (before) and output (after), from object_state
            k = event.step
            before = _object(td["next", "object_state"][k - 1], task)
            after = _object(td["next", "object_state"][k], task)
            assert abs(np.linalg.norm(after - before) - event.distance) < 1e-3
            assert abs(event.moved - event.distance) < 1e-3
            assert abs(after[2] - before[2]) < 1e-3  # in the horizontal plane
            if task == "Stack":  # cube B stays clear of cube A
                cube_a = td["next", "object_state"][k, 0:3].numpy()
                assert np.linalg.norm(after[:2] - cube_a[:2]) >= STACK_MIN_SEPARATION - 1e-3
            if task in ("Lift", "Stack"):  # within the wide placement area
                assert np.abs(after[:2]).max() <= 0.12 + 1e-3
            if task == "Door":  # the door body within DOOR_AREA
                raw = env._env
                body = raw.sim.model.body_pos[raw.sim.model._model.body(raw.door.root_body).id]
                rel = body[:2] - np.asarray(raw.table_offset)[:2]
                (x_lo, x_hi), (y_lo, y_hi) = DOOR_AREA
                assert x_lo - 1e-9 <= rel[0] <= x_hi + 1e-9 and y_lo - 1e-9 <= rel[1] <= y_hi + 1e-9
    finally:
        env.close()


def test_an_open_door_is_pushed_back_toward_closed():
    env = RobosuiteEnv("Door", pixels=False, perturb="steps=4-4,cm=6")
    raw = env._env
    try:
        env.set_seed(0)
        td = env.reset()
        for _ in range(4):
            td = env.step(_still(td))["next"]
            if _ == 2:  # open the door to 0.35 rad (its range: 0 to 0.4) before step 4
                raw.sim.data.qpos[raw.hinge_qpos_addr] = 0.35
                raw.sim.forward()
        opened = float(raw.sim.data.qpos[raw.hinge_qpos_addr])
        handle = np.array(raw._handle_xpos)
        hinge = raw.sim.data._data.xanchor[raw.sim.model._model.joint(raw.door.joints[0]).id]
        radius = float(np.linalg.norm(handle[:2] - hinge[:2]))
        td = env.step(_still(td))
        event = env.last_perturbation
        assert event.applied and event.kind == "hinge" and td["next", "perturbed"].item()
        angle = float(td["next", "object_state"][6])  # hinge_qpos
        assert abs((opened - angle) - 0.06 / radius) < 0.005
        chord = 2.0 * radius * math.sin(0.06 / radius / 2.0)  # of the handle's 6 cm arc
        assert abs(event.moved - chord) < 1e-4 and abs(event.moved - 0.06) < 1e-3
    finally:
        env.close()


def test_a_grasped_or_lifted_cube_is_not_moved():
    env = RobosuiteEnv("Lift", pixels=False, perturb="steps=4-4,cm=5")
    raw = env._env
    try:
        env.set_seed(0)
        td = env.reset()
        for i in range(8):
            if i == 3:  # lift the cube 10 cm, as if carried
                qpos = np.array(raw.sim.data.get_joint_qpos(raw.cube.joints[0]))
                qpos[2] += 0.10
                raw.sim.data.set_joint_qpos(raw.cube.joints[0], qpos)
                raw.sim.forward()
            out = env.step(_still(td))
            assert not out["next", "perturbed"].any()
            td = out["next"]
        event = env.last_perturbation
        assert event.status == "skipped" and "not resting" in event.reason
        assert event.displacement is None
    finally:
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_expert_reacts_to_the_default_disturbance(task):
    """One seeded episode per task with the default disturbance: the expert still succeeds
    (50-episode figures: benchmarks/expert_success.py --seed-start 10000 --perturb default)."""
    env = RobosuiteEnv(task, pixels=False, perturb="default")
    try:
        td = _rollout(env, 10000, env.horizon, ScriptedExpert(task))
        assert env.last_perturbation.applied
        assert td["next", "perturbed"].sum() == 1
        assert td["next", "success"].any()
    finally:
        env.close()


@pytest.mark.slow
def test_perturb_reaches_parallel_env_workers():
    env = RobosuiteEnv("Lift", pixels=False, perturb="steps=1-1,cm=5", num_workers=2)
    try:
        assert env.observation_spec["perturbed"].shape == (2, 1)
        env.set_seed(0)
        td = env.rollout(3, break_when_any_done=False)
        assert td["next", "perturbed"].reshape(2, 3).tolist() == [[False, True, False]] * 2
    finally:
        env.close()


# --------------------------------------------------------------------------------------------
# flags and recordings
# --------------------------------------------------------------------------------------------
def _load_script(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_collect_and_record_take_a_perturb_flag():
    from ac2vla_rl.viz.__main__ import RecordOptions

    collect = _load_script("collect_script_perturb", REPO / "train" / "collect.py")
    assert collect.parse_options([]).perturb == "none"
    assert collect.parse_options(["--perturb", "steps=8-25,cm=4-8"]).perturb == (
        "steps=8-25,cm=4-8"
    )
    assert (
        "steps=A-B,cm=LO-HI"
        in collect.CollectOptions.__dataclass_fields__["perturb"].metadata["help"]
    )
    from ac2vla_rl.cli import parse_options

    assert parse_options(RecordOptions, []).perturb == "none"
    assert parse_options(RecordOptions, ["--perturb", "default"]).perturb == "default"


def test_collect_main_rejects_a_bad_perturb_before_collecting():
    collect = _load_script("collect_script_perturb2", REPO / "train" / "collect.py")
    with pytest.raises(ValueError, match="accepted"):
        collect.main(["--dry-run", "--episodes", "1", "--tasks", "Lift", "--perturb", "cm=99"])


def _read_events(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        if chunk.is_static or "step" not in chunk.timeline_names:
            continue
        entity = chunk.entity_path.lstrip("/")
        if not entity.endswith("perturbed"):
            continue
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist()
        texts = (
            batch.column("TextLog:text").to_pylist()
            if "TextLog:text" in batch.schema.names
            else [None] * len(steps)
        )
        out[entity] += list(zip(steps, texts, strict=True))
    return out


@pytest.mark.filterwarnings("ignore:RerunLogger")
def test_a_perturbed_step_is_an_event_on_the_recording_timeline(tmp_path):
    from ac2vla_rl.viz import RerunLogger

    path = tmp_path / "run.rrd"
    steps = 5
    flags = torch.zeros(steps, 1, dtype=torch.bool)
    flags[2] = True
    with RerunLogger(path) as logger:
        logger.new_episode("Lift", seed=0)
        for t in range(steps):
            td = TensorDict(
                {
                    "task_id": torch.tensor([0]),
                    "action": torch.zeros(7),
                    ("next", "done"): torch.tensor([t == steps - 1]),
                    ("next", "perturbed"): flags[t],
                },
                [],
            )
            logger.log_step(td, event="cube moved 5 cm" if t == 2 else None)
    events = _read_events(path)
    assert [s for s, _ in events["events/perturbed"]] == [2]
    assert "cube moved 5 cm" in events["events/perturbed"][0][1][0]
    assert [s for s, _ in events["gates/perturbed"]] == [2]
    # a standard-suite step logs no event
    plain = tmp_path / "plain.rrd"
    with RerunLogger(plain) as logger:
        logger.log_step(TensorDict({"action": torch.zeros(7)}, []))
    assert not _read_events(plain)


@pytest.mark.filterwarnings("ignore:RerunLogger")
def test_record_logs_the_displacement_of_a_perturbed_episode(tmp_path):
    from ac2vla_rl.viz.record import record

    class Still(torch.nn.Module):
        def forward(self, td):
            return td.set("action", torch.zeros(*td.batch_size, 7))

    out = tmp_path / "run.rrd"
    res = record(
        "Lift", {"still": Still()}, episodes=1, out=out, max_steps=5, perturb="steps=2-2,cm=5"
    )
    assert res["still"]["lengths"] == [5]
    (step, text), *rest = _read_events(out)["events/perturbed"]
    assert not rest and step == 2
    assert "object displaced at episode step 2: 5.0 cm" in text[0]


def test_pixels_rendered_after_the_step_show_the_moved_object():
    env = RobosuiteEnv("Lift", image_size=48, perturb="steps=3-3,cm=8")
    try:
        td = _rollout(env, 2, 6)
        assert env.last_perturbation.applied
        frames = td["next", "pixels"].float()
        change = (frames[1:] - frames[:-1]).abs().mean(dim=(1, 2, 3))  # step t+1 against t
        assert int(change.argmax()) + 1 == 3
        assert change[2] > 5 * change[torch.arange(len(change)) != 2].max()
    finally:
        env.close()
