"""Behaviour cloning: data pipeline, loss falls, exact resume, CLI options."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from torchrl.data import LazyMemmapStorage, ReplayBuffer

from ac2vla_rl.bc import BCDataset, BCOptions, chunk_indices, random_shift, step_generator, train_bc
from ac2vla_rl.models import VLAConfig
from ac2vla_rl.policy import DenseVLAPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
import pretrain  # noqa: E402
from _bc_data import CFG, demos  # noqa: E402


def test_chunks_are_consecutive_actions_padded_with_the_last_action_of_the_episode():
    data = BCDataset.from_source(demos(2, 5), chunk_len=4)
    actions = data.frames["action"]
    sample = data.get(torch.tensor([0, 3, 4, 5]))
    assert sample["action_chunk"].shape == (4, 4, 7)
    assert torch.equal(sample["action_chunk"][0], actions[0:4])
    assert torch.equal(sample["action_chunk"][1], actions[[3, 4, 4, 4]])  # episode 0 ends at 4
    assert torch.equal(sample["action_chunk"][2], actions[[4, 4, 4, 4]])
    assert torch.equal(sample["action_chunk"][3], actions[5:9])  # episode 1 starts fresh
    assert chunk_indices(torch.tensor([3, 3, 1]), 2).tolist() == [[0, 1], [1, 1], [2, 2]]


def test_memmap_buffer_and_done_flags_give_the_same_chunks(tmp_path):
    frames = demos(2, 5).storage[:10]
    rb = ReplayBuffer(storage=LazyMemmapStorage(10, scratch_dir=tmp_path))
    rb.extend(frames)
    ref = BCDataset.from_source(frames, chunk_len=4).get(torch.arange(10))["action_chunk"]
    assert torch.equal(
        BCDataset.from_source(rb, chunk_len=4).get(torch.arange(10))["action_chunk"], ref
    )
    # no episode index: episodes end at ("next", "done")
    done = (torch.arange(10) % 5 == 4)[:, None]
    by_done = frames.exclude("episode").set(("next", "done"), done)
    got = BCDataset.from_source(by_done, chunk_len=4).get(torch.arange(10))["action_chunk"]
    assert torch.equal(got, ref)


def test_concatenated_stores_keep_each_episode_chunks_inside_its_own_store():
    a, b = demos(2, 5), demos(3, 5)
    da, db = BCDataset.from_source(a, chunk_len=4), BCDataset.from_source(b, chunk_len=4)
    both = BCDataset.concat([da, db])
    assert len(both) == len(da) + len(db) == 25
    got = both.get(torch.arange(25))
    assert torch.equal(got["action_chunk"][:10], da.get(torch.arange(10))["action_chunk"])
    assert torch.equal(got["action_chunk"][10:], db.get(torch.arange(15))["action_chunk"])
    assert torch.equal(got["pixels"][10:], db.get(torch.arange(15))["pixels"])
    # the last frame of the first store pads with its own last action, not the next store's
    assert torch.equal(got["action_chunk"][9], da.frames["action"][[9, 9, 9, 9]])
    assert BCDataset.concat([da]) is da
    with pytest.raises(ValueError, match="chunk length"):
        BCDataset.concat([da, BCDataset.from_source(demos(), chunk_len=3)])
    with pytest.raises(ValueError, match="at least one"):
        BCDataset.concat([])


def test_pretrain_takes_several_demo_stores():
    assert pretrain.parse_args(["--demos", "a", "b"]).demos == ["a", "b"]
    assert pretrain.parse_args(["--demos", "a"]).demos == ["a"]


def test_chunk_length_must_match_the_model():
    data = BCDataset.from_source(demos(), chunk_len=5)
    with pytest.raises(ValueError, match="chunk_len=4"):
        train_bc(CFG, data, BCOptions(steps=1, progress=False))


def test_dataset_without_episode_index_is_refused():
    td = demos().storage[:15].exclude("episode")
    with pytest.raises(KeyError, match="episode"):
        BCDataset.from_source(td, chunk_len=4)


def test_random_shift_is_seeded_and_keeps_shape():
    x = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8)
    a = random_shift(x, 2, step_generator(0, 5))
    assert a.shape == x.shape and a.dtype == torch.uint8
    assert torch.equal(a, random_shift(x, 2, step_generator(0, 5)))
    assert torch.equal(random_shift(x, 0, step_generator(0, 5)), x)


@pytest.mark.parametrize("token_drop", [0.0, 0.5])  # 0.5: half of each batch pruned
def test_tiny_config_trains_and_the_loss_falls(token_drop):
    opts = BCOptions(
        steps=60,
        batch_size=15,
        lr=3e-3,
        warmup_steps=5,
        shift_pixels=0,
        log_every=1,
        progress=False,
        token_drop=token_drop,
        token_keep=[0.5, 1.0],
    )
    result = train_bc(CFG, demos(), opts)
    losses = [h["loss"] for h in result.history]
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.7 * first, (first, last)
    assert not result.model.training
    assert all(h["samples_per_s"] > 0 for h in result.history)


def _opts(path, steps=6):
    return BCOptions(
        steps=steps,
        batch_size=6,
        lr=1e-3,
        warmup_steps=2,
        checkpoint_path=str(path),
        checkpoint_every=3,
        log_every=1,
        progress=False,
        shift_pixels=2,
    )


def test_resume_after_interruption_gives_identical_weights(tmp_path):
    data = BCDataset.from_source(demos(), chunk_len=CFG.chunk_len)
    straight = train_bc(CFG, data, _opts(tmp_path / "straight.pt"))

    class Interrupt(Exception):
        pass

    # interrupted run: stop right after the step-3 checkpoint is written
    path = tmp_path / "resumed.pt"
    opts = _opts(path)
    import ac2vla_rl.bc as bc

    real_save = bc._save

    def save_then_stop(*args):
        real_save(*args)
        raise Interrupt

    bc._save = save_then_stop
    try:
        with pytest.raises(Interrupt):
            train_bc(CFG, data, opts)
    finally:
        bc._save = real_save
    assert torch.load(path, weights_only=True)["trainer"]["step"] == 3
    torch.manual_seed(12345)  # a "new process": global RNG elsewhere
    resumed = train_bc(CFG, data, opts)
    assert resumed.step == 6
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]
    # the trainer checkpoint is also a policy checkpoint
    policy = DenseVLAPolicy.from_checkpoint(path)
    assert all(torch.equal(policy.model.state_dict()[k], a[k]) for k in a)


def test_resume_with_changed_options_is_refused(tmp_path):
    data = BCDataset.from_source(demos(), chunk_len=CFG.chunk_len)
    train_bc(CFG, data, _opts(tmp_path / "run.pt", steps=3))
    changed = _opts(tmp_path / "run.pt", steps=3)
    changed.lr = 5e-4
    with pytest.raises(ValueError, match="lr"):
        train_bc(CFG, data, changed)


def test_closed_loop_check_is_logged_and_keeps_training_deterministic(tmp_path):
    data = BCDataset.from_source(demos(), chunk_len=CFG.chunk_len)
    calls = []

    def fake_eval(policy, task, episodes, seed):
        calls.append((task, episodes, seed))
        torch.rand(10)  # consumes global RNG: must not change training
        return {"success_rate": 0.5}

    opts = BCOptions(
        steps=4,
        batch_size=6,
        eval_every=2,
        eval_tasks=["Lift"],
        eval_episodes=1,
        progress=False,
        log_every=1,
    )
    with_eval = train_bc(CFG, data, opts, evaluate=fake_eval)
    opts.eval_every = 0
    without = train_bc(CFG, data, opts)
    assert calls == [("Lift", 1, 0), ("Lift", 1, 0)]
    assert [h["success/Lift"] for h in with_eval.history if "success/Lift" in h] == [0.5, 0.5]
    a, b = with_eval.model.state_dict(), without.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_pretrain_flags_come_from_the_documented_dataclass():
    args = pretrain.parse_args(
        ["--steps", "10", "--eval-tasks", "Lift", "Door", "--threads", "none"]
    )
    assert args.bc.steps == 10 and args.bc.eval_tasks == ["Lift", "Door"] and args.threads is None
    assert args.bc.batch_size == pretrain.PretrainArgs().bc.batch_size


def test_pretrain_keeps_every_flag_and_default_of_before_embedding_bc_options():
    import dataclasses

    args = pretrain.parse_args([])
    values = {**dataclasses.asdict(args), **dataclasses.asdict(args.bc)}
    # the flags train/pretrain.py had when PretrainArgs copied BCOptions' fields, and their
    # defaults (--checkpoint-every was 250 in the script: BCOptions' default now)
    before = {
        "demos": ["demos"],  # was one folder; one folder still parses to this
        "out": "checkpoints/dense.pt",
        "train_checkpoint": "checkpoints/dense.train.pt",
        "text_encoder": "minilm",
        "threads": 2,
        "steps": 4000,
        "batch_size": 32,
        "lr": 3e-4,
        "seed": 0,
        "shift_pixels": 4,
        "checkpoint_every": 250,
        "eval_every": 0,
        "eval_tasks": ["Lift"],
        "eval_episodes": 5,
        "device": "cpu",
        "init_from": None,
        "task_weights": None,
        "amp": False,
        "warmup_steps": 200,
        "hash_frames": 2000,
        "model": "{}",
    }
    assert {k: values[k] for k in before} == before
    # the options train_bc gets: as the script built them by hand (the rest BCOptions' defaults)
    assert args.bc == BCOptions(checkpoint_path="checkpoints/dense.train.pt", checkpoint_every=250)
    given = pretrain.parse_args(
        ["--train-checkpoint", "t.pt", "--checkpoint-every", "7", "--task-weights", "2", "1"]
        + ["--amp", "--init-from", "a.pt", "--device", "cuda", "--warmup-steps", "5"]
    )
    assert given.bc.checkpoint_path == "t.pt" and given.bc.checkpoint_every == 7
    assert given.bc.task_weights == [2.0, 1.0] and given.bc.amp and given.bc.init_from == "a.pt"
    assert (given.bc.device, given.bc.warmup_steps) == ("cuda", 5)
    with pytest.raises(SystemExit):  # the trainer checkpoint is --train-checkpoint only
        pretrain.parse_args(["--checkpoint-path", "x.pt"])


def test_docstring_examples_run():
    import doctest
    import warnings

    import ac2vla_rl.bc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = doctest.testmod(ac2vla_rl.bc)
    assert result.failed == 0 and result.attempted > 0


def test_warm_start_continues_from_the_checkpoint_weights(tmp_path):
    first = train_bc(CFG, demos(), _opts(tmp_path / "a.pt", steps=4), instructions=["a"] * 4)
    warm = train_bc(
        None,
        demos(),
        BCOptions(steps=0, batch_size=4, progress=False, init_from=str(tmp_path / "a.pt")),
    )
    for key, value in first.model.state_dict().items():
        assert torch.equal(value, warm.model.state_dict()[key]), key
    # and trains on from there with its own optimizer and schedule
    more = train_bc(
        None,
        demos(),
        BCOptions(steps=3, batch_size=4, progress=False, init_from=str(tmp_path / "a.pt")),
    )
    assert more.step == 3
    changed = [
        k
        for k, v in first.model.state_dict().items()
        if not torch.equal(v, more.model.state_dict()[k])
    ]
    assert changed
    with pytest.raises(ValueError, match="warm-start"):
        train_bc(
            VLAConfig(**{**CFG.to_dict(), "n_layers": 2}),
            demos(),
            BCOptions(steps=1, batch_size=4, progress=False, init_from=str(tmp_path / "a.pt")),
        )


def test_task_weights_set_how_often_each_task_is_drawn():
    from ac2vla_rl.bc import _frame_weights

    data = BCDataset.from_source(demos(n_episodes=4), chunk_len=CFG.chunk_len)
    w = _frame_weights(data, [3, 1, 0, 1])
    task = data.frames["task_id"].reshape(-1)
    assert bool((w[task == 2] == 0).all()) and bool((w[task == 0] == 3).all())
    drawn = torch.multinomial(w, 4000, replacement=True, generator=torch.Generator().manual_seed(0))
    share = (task[drawn] == 0).float().mean().item()
    assert abs(share - 0.6) < 0.05  # 3 / (3 + 1 + 0 + 1), equal frames per task
    with pytest.raises(ValueError, match="task ids"):
        _frame_weights(data, [1, 1])
    with pytest.raises(ValueError, match="finite weights"):
        _frame_weights(data, [1, -1, 1, 1])


def test_store_weights_set_how_often_each_concatenated_store_is_drawn():
    from ac2vla_rl.bc import _frame_weights

    one = BCDataset.from_source(demos(n_episodes=4), chunk_len=CFG.chunk_len)
    two = BCDataset.from_source(demos(n_episodes=2), chunk_len=CFG.chunk_len)
    data = BCDataset.concat([one, two])
    assert data.store.tolist() == [0] * len(one) + [1] * len(two)
    w = _frame_weights(data, None, [1, 0.5])
    assert bool((w[: len(one)] == 1).all()) and bool((w[len(one) :] == 0.5).all())
    # multiplied with the task weights
    both = _frame_weights(data, [2, 1, 1, 1], [1, 0.5])
    task = data.frames["task_id"].reshape(-1)
    assert float(both[len(one) :][task[len(one) :] == 0][0]) == 1.0
    assert float(both[: len(one)][task[: len(one)] == 0][0]) == 2.0
    with pytest.raises(ValueError, match="store_weights has 1 entries"):
        _frame_weights(data, None, [1])
    with pytest.raises(ValueError, match="every frame"):
        _frame_weights(data, None, [0, 0])


def test_train_bc_draws_only_the_tasks_with_weight(monkeypatch):
    drawn = []
    get = BCDataset.get

    def recording_get(self, indices):
        drawn.append(self.frames["task_id"].reshape(-1)[indices])
        return get(self, indices)

    monkeypatch.setattr(BCDataset, "get", recording_get)
    opts = BCOptions(steps=5, batch_size=8, progress=False, task_weights=[0, 1, 0, 0])
    train_bc(CFG, demos(n_episodes=4), opts, instructions=["a"] * 4)
    assert len(drawn) == 5 and bool((torch.cat(drawn) == 1).all())


def test_bf16_autocast_training_lowers_the_loss_too():
    opts = BCOptions(
        steps=40, batch_size=8, lr=3e-3, warmup_steps=2, progress=False, log_every=1, amp=True
    )
    dtypes = set()

    def hook(module, args, output):
        if isinstance(module, torch.nn.Linear) and module.training:
            dtypes.add(output.dtype)

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    try:
        result = train_bc(CFG, demos(), opts, instructions=["a"] * 4)
    finally:
        handle.remove()
    losses = [h["loss"] for h in result.history]
    assert sum(losses[-10:]) / 10 < 0.8 * sum(losses[:10]) / 10
    assert torch.bfloat16 in dtypes  # the training matmuls ran under bf16 autocast
    assert all(p.dtype == torch.float32 for p in result.model.parameters())
