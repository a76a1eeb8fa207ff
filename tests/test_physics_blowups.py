"""Physics blow-ups end the episode as truncated, with the reason logged, and collectors go on.

Two planted instabilities: a huge joint velocity (MuJoCo raises its BADQVEL warning and silently
resets the state to the initial pose, so without the check the robot would teleport
mid-episode), and NaN in a state observation.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy

from ac2vla_rl.envs import RobosuiteEnv

pytestmark = pytest.mark.reliability
LOGGER = "ac2vla_rl.envs.robosuite_env"


@pytest.fixture(scope="module")
def env():
    env = RobosuiteEnv("Lift", pixels=False)
    yield env
    env.close()


def _step(env, td):
    td = td.clone()
    td["action"] = torch.zeros(7)
    return env.step(td)["next"]


def test_a_mujoco_instability_truncates_the_episode_and_logs_why(env, caplog):
    env.set_seed(0)
    td = _step(env, env.reset())
    assert not td["done"].item()
    before = env.unstable_episodes
    env._env.sim.data.qvel[:] = 1e12  # planted: the next step blows up
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = _step(env, td)
    assert out["truncated"].item() and out["done"].item() and not out["terminated"].item()
    assert not out["success"].item() and out["reward"].item() == 0.0
    assert env.unstable_episodes == before + 1
    (record,) = [r for r in caplog.records if r.name == LOGGER]
    assert "physics unstable at step 2" in record.getMessage()
    assert "BADQVEL" in record.getMessage()
    # a stable step afterwards is not flagged
    out = _step(env, env.reset())
    assert not out["done"].item() and env.unstable_episodes == before + 1


def test_nan_in_the_state_truncates_the_episode_with_a_finite_observation(env, caplog, monkeypatch):
    env.set_seed(0)
    td = env.reset()
    real = env._env.step

    def nan_step(action):
        obs, reward, done, info = real(action)
        obs["robot0_eef_pos"] = np.full(3, np.nan)
        return obs, reward, done, info

    monkeypatch.setattr(env._env, "step", nan_step)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = _step(env, td)
    assert out["truncated"].item() and out["done"].item()
    assert torch.isfinite(out["proprio"]).all() and torch.isfinite(out["object_state"]).all()
    assert any("NaN or inf in robot0_eef_pos" in r.getMessage() for r in caplog.records)


def test_a_collector_runs_through_a_planted_blowup(caplog):
    env = RobosuiteEnv("Lift", pixels=False, horizon=40)
    real, calls = env._env.step, {"n": 0}

    def step(action):
        calls["n"] += 1
        if calls["n"] == 7:  # planted at the 7th physics step of the run
            env._env.sim.data.qvel[:] = 1e12
        return real(action)

    env._env.step = step
    try:
        collector = Collector(
            env, RandomPolicy(env.action_spec), frames_per_batch=30, total_frames=30
        )
        with caplog.at_level(logging.WARNING, logger=LOGGER):
            data = next(iter(collector))
        collector.shutdown()
    finally:
        env.close()
    truncated = data["next", "truncated"].reshape(-1)
    assert truncated[6] and not truncated[:6].any()
    traj = data["collector", "traj_ids"].reshape(-1)
    assert traj[7] == traj[6] + 1 and (traj[7:] == traj[7]).all()  # a new episode began
    assert torch.isfinite(data["next", "proprio"]).all()
    assert any("physics unstable" in r.getMessage() for r in caplog.records)
