"""DenseVLAPolicy: output keys and shapes, noise seeding, checkpoints and their errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from ac2vla_rl.keys import GATE_KEYS, ROUTE_KEYS
from ac2vla_rl.models import VLAConfig, dense_step_flops
from ac2vla_rl.models.checkpoint import KINDS
from ac2vla_rl.policy import DenseVLAPolicy

CHECKPOINT_FORMAT, CHECKPOINT_VERSION, _ = KINDS["teacher"]

CFG = VLAConfig(
    image_size=16,
    d_model=16,
    n_heads=2,
    n_layers=3,
    head_width=16,
    head_heads=2,
    max_text_tokens=6,
    text_dim=8,
)


def make_policy(seed: int | None = 0, **kw) -> DenseVLAPolicy:
    torch.manual_seed(0)
    policy = DenseVLAPolicy(config=CFG, seed=seed, **kw)
    for p in policy.model.head.parameters():  # non-zero head so actions depend on everything
        torch.nn.init.normal_(p, std=0.3)
    return policy.eval()


def obs(*batch: int, task: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (*batch, 3, 16, 16), dtype=torch.uint8, generator=g),
            "proprio": torch.randn(*batch, 9, generator=g),
            "task_id": torch.full((*batch, 1), task, dtype=torch.int64),
            # action context and cache keys: accepted, unused
            "prev_action": torch.ones(*batch, 7),
            "action_delta": torch.ones(*batch, 7),
            "action_delta_norm": torch.ones(*batch, 1),
            "step_count": torch.zeros(*batch, 1, dtype=torch.int64),
            "cache": {"z": torch.zeros(*batch, 2, 16)},
        },
        batch_size=batch,
    )


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)], ids=["unbatched", "batched", "2d-batch"])
def test_policy_writes_all_keys_with_dense_values_and_shapes(batch):
    policy = make_policy()
    assert isinstance(policy, TensorDictModuleBase)
    out = policy(obs(*batch))
    L, nv = CFG.n_layers, CFG.n_vision
    expected = {
        "action": (7,),
        "action_chunk": (16, 7),
        ("gates", "cache"): (1,),
        ("gates", "tokens"): (nv,),
        ("gates", "layers"): (L,),
        ("route", "cache_request"): (1,),
        ("route", "cache_hit"): (1,),
        ("route", "token_mask"): (nv,),
        ("route", "layer_mask"): (L,),
        ("route", "flops"): (1,),
    }
    assert set(expected) == {"action", "action_chunk", *GATE_KEYS, *ROUTE_KEYS}
    for key, shape in expected.items():
        assert out[key].shape == (*batch, *shape), key
    assert (out["gates", "cache"] == 0).all() and (out["gates", "tokens"] == 1).all()
    assert (out["gates", "layers"] == 1).all()
    assert out["route", "token_mask"].dtype == torch.bool and out["route", "token_mask"].all()
    assert out["route", "layer_mask"].all()
    assert not out["route", "cache_request"].any() and not out["route", "cache_hit"].any()
    assert out["action"].abs().max() <= 1.0
    assert torch.equal(out["action"], out["action_chunk"][..., 0, :].clamp(-1, 1))
    n_text = int(policy.model.text.mask[0].sum())
    assert (out["route", "flops"] == float(dense_step_flops(CFG, n_text=n_text)["total"])).all()


def test_policy_actions_are_the_models_ddim_samples_for_the_same_noise():
    policy = make_policy(seed=None)
    td = obs(3)
    torch.manual_seed(5)
    batched = policy(td.clone())["action_chunk"]
    # the same global-RNG noise, drawn explicitly
    torch.manual_seed(5)
    noise = torch.randn(3, 16, 7)
    with torch.no_grad():
        z = policy.model.forward_z(td["pixels"], td["proprio"], td["task_id"])
        ref = policy.model.head.sample(z, noise=noise)
    assert torch.allclose(batched, ref, atol=1e-5)


def test_same_noise_seed_gives_identical_actions():
    a = make_policy(seed=3)(obs(2))["action_chunk"]
    b = make_policy(seed=3)(obs(2))["action_chunk"]
    c = make_policy(seed=4)(obs(2))["action_chunk"]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    p = make_policy(seed=3)
    first = p(obs(2))["action_chunk"]
    p.reset_noise(3)
    assert torch.equal(p(obs(2))["action_chunk"], first)


def test_ensembling_blends_chunks_per_env_and_restarts_where_step_count_is_zero():
    policy = make_policy(ensemble=True)
    first = policy(obs(2))  # both envs start (step_count 0): the chunk's own first action
    assert torch.equal(first["action"], first["action_chunk"][:, 0].clamp(-1, 1))
    td = obs(2)
    td["step_count"] = torch.tensor([[1], [0]])  # env 0 goes on, env 1 starts again
    second = policy(td)
    own = second["action_chunk"][:, 0].clamp(-1, 1)
    assert torch.equal(second["action"][1], own[1])
    assert not torch.allclose(second["action"][0], own[0])  # blended with step 0's chunk
    single = make_policy(ensemble=True)
    assert single(obs())["action"].shape == (7,)


def test_checkpoint_round_trip_gives_same_outputs(tmp_path):
    policy = make_policy(seed=1)
    path = tmp_path / "sub" / "dense.pt"
    policy.save_checkpoint(path, metadata={"note": "test"})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["version"] == CHECKPOINT_VERSION
    assert raw["config"] == CFG.to_dict() and raw["metadata"] == {"note": "test"}
    loaded = DenseVLAPolicy.from_checkpoint(path, seed=1, device="cpu")
    assert loaded.config == CFG
    assert torch.equal(loaded(obs(2))["action_chunk"], make_policy(seed=1)(obs(2))["action_chunk"])
    assert not list(tmp_path.glob("sub/.*.tmp"))  # atomic write leaves no temporary file


def test_missing_checkpoint_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        DenseVLAPolicy.from_checkpoint(tmp_path / "nope.pt")


def test_corrupt_checkpoint_raises_value_error(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match="not a readable torch checkpoint"):
        DenseVLAPolicy.from_checkpoint(garbage)
    good = tmp_path / "good.pt"
    make_policy().save_checkpoint(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable torch checkpoint"):
        DenseVLAPolicy.from_checkpoint(truncated)
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="not a checkpoint dict"):
        DenseVLAPolicy.from_checkpoint(tmp_path / "list.pt")


def _edited(tmp_path, name, edit):
    path = tmp_path / name
    make_policy().save_checkpoint(path)
    data = torch.load(path, weights_only=True)
    edit(data)
    torch.save(data, path)
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.pop("state_dict"), "missing checkpoint keys: state_dict"),
        (lambda d: d.update(version=99), "format version 99"),
        (lambda d: d.update(format="something.else"), "format 'something.else'"),
        (lambda d: d["config"].update(d_model=32, n_heads=2), "do not fit"),
        (lambda d: d["config"].update(bogus=1), "invalid VLAConfig"),
        (lambda d: d["state_dict"].pop("cognition"), "do not fit"),
    ],
    ids=["no-weights", "version", "format", "config-mismatch", "unknown-field", "missing-key"],
)
def test_mismatched_checkpoint_raises_value_error_naming_the_problem(tmp_path, edit, match):
    path = _edited(tmp_path, "bad.pt", edit)
    with pytest.raises(ValueError, match=match):
        DenseVLAPolicy.from_checkpoint(path)


def test_docstring_examples_run():
    import doctest

    import ac2vla_rl.policy.dense

    result = doctest.testmod(ac2vla_rl.policy.dense)
    assert result.failed == 0 and result.attempted > 0


def test_shipped_teacher_loads_weights_only_and_acts():
    import ac2vla_rl

    path = ac2vla_rl.DEFAULT_TEACHER
    assert path.is_file(), f"the shipped teacher is missing: {path}"
    assert path.stat().st_size < 25 * 2**20
    raw = torch.load(path, weights_only=True, map_location="cpu")
    assert raw["config"]["text_encoder"] == "minilm"
    policy = DenseVLAPolicy.from_checkpoint(path, seed=0)
    td = TensorDict(
        {
            "pixels": torch.zeros(3, 84, 84, dtype=torch.uint8),
            "proprio": torch.zeros(9),
            "task_id": torch.tensor([0]),
        }
    )
    out = policy(td)
    assert out["action"].shape == (7,) and out["action"].abs().max() <= 1
