"""evaluate_success: structure, JSON summary, reproducibility from the seed, Wilson interval."""

from __future__ import annotations

import json

import pytest
import torch

from ac2vla_rl.eval import evaluate_success, wilson_interval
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


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(8, 10)
    assert round(lo, 4) == 0.4902 and round(hi, 4) == 0.9433
    assert wilson_interval(10, 10)[1] == 1.0


def test_evaluate_success_rejects_bad_arguments():
    with pytest.raises(ValueError, match="episodes"):
        evaluate_success(Recorder(), "Lift", episodes=0, seed=0, pixels=False)


def test_docstring_examples_run():
    import doctest

    import ac2vla_rl.eval.success

    result = doctest.testmod(ac2vla_rl.eval.success)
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
