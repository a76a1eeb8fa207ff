"""evaluate_success: structure, JSON summary, reproducibility from the seed, Wilson interval,
resuming an interrupted evaluation from its episode log."""

from __future__ import annotations

import json

import pytest
import torch

from ac2vla_rl.eval import EpisodeLog, episode_log_path, evaluate_success, wilson_interval
from ac2vla_rl.keys import FLOPS
from ac2vla_rl.models import VLAConfig
from ac2vla_rl.policy import DenseVLAPolicy


class Recorder:
    """A trivial policy (random actions from its own seeded generator) that records what it saw."""

    def __init__(self):
        self.first_obs: list[torch.Tensor] = []
        self.gen = torch.Generator()

    def reset_noise(self, seed: int) -> None:
        self.gen.manual_seed(seed)

    def __call__(self, td):
        if int(td["step_count"]) == 0:
            self.first_obs.append(td["object_state"].clone())
        td["action"] = torch.rand(7, generator=self.gen) * 2 - 1
        return td


def test_evaluate_success_returns_the_summary_and_writes_json(tmp_path):
    path = tmp_path / "out" / "lift.json"
    res = evaluate_success(
        Recorder(), "Lift", episodes=3, seed=0, pixels=False, max_steps=4, json_path=path
    )
    assert res["task"] == "Lift" and res["episodes"] == 3 and res["seed"] == 0
    assert res["episode_success"] == [False, False, False]
    assert res["episode_seeds"] == [0, 1, 2]
    assert res["success_rate"] == 0.0 and res["successes"] == 0
    assert res["lengths"] == [4, 4, 4] and res["mean_length"] == 4
    lo, hi = res["ci95"]
    assert lo == 0.0 and 0.4 < hi < 0.6  # Wilson, 0/3
    assert json.loads(path.read_text()) == json.loads(json.dumps(res))


def test_evaluate_success_is_reproducible_from_the_seed():
    a, b, c = Recorder(), Recorder(), Recorder()
    ra = evaluate_success(a, "Lift", episodes=2, seed=7, pixels=False, max_steps=3)
    rb = evaluate_success(b, "Lift", episodes=2, seed=7, pixels=False, max_steps=3)
    evaluate_success(c, "Lift", episodes=2, seed=8, pixels=False, max_steps=3)
    # the Collector probes the policy once on its construction reset: keep the episodes' starts
    assert len(a.first_obs) == 1 + 2
    a.first_obs, b.first_obs, c.first_obs = a.first_obs[-2:], b.first_obs[-2:], c.first_obs[-2:]
    assert all(torch.equal(x, y) for x, y in zip(a.first_obs, b.first_obs, strict=True))
    assert not torch.equal(a.first_obs[0], a.first_obs[1])  # episodes differ from each other
    assert torch.equal(a.first_obs[1], c.first_obs[0])  # episode i is seeded seed + i
    assert {k: v for k, v in ra.items() if k != "wall_s"} == {
        k: v for k, v in rb.items() if k != "wall_s"
    }


def test_evaluate_success_runs_a_dense_policy_on_pixels():
    cfg = VLAConfig(
        image_size=32,
        d_model=16,
        n_heads=2,
        n_layers=1,
        head_width=16,
        head_heads=2,
        max_text_tokens=6,
        text_dim=8,
    )
    policy = DenseVLAPolicy(config=cfg, seed=0)
    res = evaluate_success(policy, "Lift", episodes=2, seed=0, image_size=32, max_steps=2)
    assert res["lengths"] == [2, 2] and res["episode_success"] == [False, False]
    # the per-step means of the route keys: a dense step everywhere
    n_text = int(policy.model.text.mask[0].sum())
    assert res["flops_per_step"] == pytest.approx(policy.step_flops(n_text))
    assert res["tokens_kept"] == cfg.n_vision and res["layers_run"] == cfg.n_layers
    assert res["cache_hit_rate"] == 0.0 and res["cache_request_rate"] == 0.0


class Crashing(Recorder):
    """A Recorder that writes a route key depending on what it sees (so that episodes' stats
    differ), and raises on its ``crash_at``-th call: a crash in the middle of an evaluation."""

    def __init__(self, crash_at: int | None = None):
        super().__init__()
        self.calls, self.crash_at = 0, crash_at

    def __call__(self, td):
        self.calls += 1
        if self.calls == self.crash_at:
            raise RuntimeError("planted crash")
        td = super().__call__(td)
        td[FLOPS] = td["object_state"].double().abs().sum().reshape(1)
        return td


def _without_time(res: dict) -> dict:
    return {k: v for k, v in res.items() if k not in ("wall_s", "resumed_episodes")}


def test_an_interrupted_evaluation_resumes_from_its_episode_log_to_the_same_summary(tmp_path):
    run = dict(episodes=4, seed=3, pixels=False, max_steps=4, resume_key={"policy": "crashing"})
    whole = evaluate_success(Crashing(), "Lift", json_path=tmp_path / "a" / "Lift.json", **run)
    assert whole["resumed_episodes"] == 0 and len(set(whole["episode_seeds"])) == 4
    assert not episode_log_path(tmp_path / "a" / "Lift.json").exists()  # removed at the end

    path = tmp_path / "b" / "Lift.json"
    # calls: the collector's probe, then 4 per episode; the 11th is in episode 2
    with pytest.raises(RuntimeError, match="planted crash"):
        evaluate_success(Crashing(crash_at=11), "Lift", json_path=path, **run)
    log = episode_log_path(path)
    assert not path.exists() and len(log.read_text().splitlines()) == 1 + 2  # header, 2 episodes
    again = Crashing()
    resumed = evaluate_success(again, "Lift", json_path=path, **run)
    assert resumed["resumed_episodes"] == 2
    assert _without_time(resumed) == _without_time(whole)
    assert json.loads(path.read_text())["flops_per_step"] == whole["flops_per_step"]
    assert len(again.first_obs) == 1 + 2  # the probe, then only episodes 2 and 3 ran
    assert not log.exists()


@pytest.mark.slow
def test_an_interrupted_evaluation_resumes_with_worker_processes_to_the_same_summary(tmp_path):
    run = dict(episodes=5, seed=3, pixels=False, max_steps=4, resume_key={"policy": "crashing"})
    whole = evaluate_success(Crashing(), "Lift", **run)
    path = tmp_path / "Lift.json"
    with pytest.raises(RuntimeError, match="planted crash"):  # episodes 0 and 1 finish
        evaluate_success(Crashing(crash_at=11), "Lift", json_path=path, **run)
    resumed = evaluate_success(Crashing(), "Lift", json_path=path, workers=2, **run)
    assert resumed["resumed_episodes"] == 2
    assert _without_time(resumed) == _without_time(whole)
    assert not episode_log_path(path).exists()


def test_an_episode_log_of_another_evaluation_is_discarded_with_a_warning(tmp_path, caplog):
    path = tmp_path / "Lift.json"
    run = dict(episodes=2, seed=0, pixels=False, max_steps=3, json_path=path)
    with pytest.raises(RuntimeError):
        evaluate_success(Crashing(crash_at=5), "Lift", resume_key={"checkpoint": "aaa"}, **run)
    assert episode_log_path(path).exists()
    with caplog.at_level("WARNING", logger="ac2vla_rl.eval.episode_log"):
        res = evaluate_success(Crashing(), "Lift", resume_key={"checkpoint": "bbb"}, **run)
    assert res["resumed_episodes"] == 0
    assert "another evaluation (differs in: policy)" in caplog.text


def test_an_episode_log_ignores_a_killed_writers_partial_last_line(tmp_path):
    path = tmp_path / "Lift.episodes.jsonl"
    log = EpisodeLog(path, {"seed": 0})
    log.add(0, (True, 5, {"flops_per_step": 2.5}))
    log.add(1, (False, 7, {}))
    log.close()
    path.write_text(path.read_text() + '{"index": 2, "succ')  # cut mid-line by a kill
    reopened = EpisodeLog(path, {"seed": 0})
    assert reopened.done == {0: (True, 5, {"flops_per_step": 2.5}), 1: (False, 7, {})}
    reopened.add(2, (True, 3, {}))  # appends on a line of its own
    assert sorted(EpisodeLog(path, {"seed": 0}).done) == [0, 1, 2]
    path.write_text('{"format": 1, "ke')  # killed while writing the header
    assert EpisodeLog(path, {"seed": 0}).done == {} and not path.exists()


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(8, 10)
    assert round(lo, 4) == 0.4902 and round(hi, 4) == 0.9433
    assert wilson_interval(10, 10)[1] == 1.0


def test_evaluate_success_rejects_bad_arguments():
    with pytest.raises(ValueError, match="episodes"):
        evaluate_success(Recorder(), "Lift", episodes=0, seed=0, pixels=False)


@pytest.mark.parametrize("module", ["success", "episode_log"])
def test_docstring_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"ac2vla_rl.eval.{module}"))
    assert result.failed == 0 and result.attempted > 0


def test_blind_policy_feeds_zero_images_and_leaves_the_rollout_untouched():
    from tensordict.nn import TensorDictModuleBase

    from ac2vla_rl.eval import BlindPolicy, make_eval_env

    class Recorder(TensorDictModuleBase):
        in_keys = ["pixels"]
        out_keys = ["action"]

        def __init__(self):
            super().__init__()
            self.seen = []

        def forward(self, td):
            self.seen.append(int(td["pixels"].max()))
            td["action"] = torch.zeros(7)
            return td

    env = make_eval_env("Lift", image_size=16, max_steps=3)
    try:
        sighted, blind = Recorder(), Recorder()
        env.set_seed(0)
        a = env.rollout(3, sighted)
        env.set_seed(0)
        b = env.rollout(3, BlindPolicy(blind))
    finally:
        env.close()
    assert min(sighted.seen) > 0 and max(blind.seen) == 0
    assert torch.equal(a["pixels"], b["pixels"])  # the recorded observations keep their images


def test_the_resume_key_names_an_untrained_routers_config_and_leaves_dense_keys_as_before(
    monkeypatch, tmp_path
):
    from ac2vla_rl.eval import evaluate as evaluate_module

    keys = []

    def fake(policy, task, **kw):
        keys.append(kw["resume_key"])
        return dict(
            successes=0, episodes=1, success_rate=0.0, ci95=(0.0, 1.0), mean_length=1.0, wall_s=0.0
        )

    monkeypatch.setattr(evaluate_module, "evaluate_success", fake)
    common = ["--tasks", "Lift", "--episodes", "1", "--out-dir", str(tmp_path), "--no-time-dense"]
    evaluate_module.main(common)
    evaluate_module.main([*common, "--mode", "tokens", "--router", "none"])
    dense, routed = keys
    assert "router_config" not in dense  # logs written before the key was added still resume
    assert routed["router"] is None and routed["router_config"]["position_bias"] is True
