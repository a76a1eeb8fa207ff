"""Drawing the expert's recoveries more often (``BCOptions.recovery_weight``, ``recovery_age``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from ac2vla_rl.bc import BCDataset, BCOptions, _frame_weights, recovery_age, train_bc
from ac2vla_rl.envs.experts import Phase

sys.path.insert(0, str(Path(__file__).parent))
from _bc_data import CFG, demos  # noqa: E402

A, D, G, L, R = (
    int(p) for p in (Phase.APPROACH, Phase.DESCEND, Phase.GRASP, Phase.LIFT, Phase.RETREAT)
)


def test_a_recovery_starts_where_the_expert_goes_back_a_phase_and_ages_until_the_episode_ends():
    phase = torch.tensor([A, D, D, A, A, D, G, L, A, D, G, L])
    episode = torch.tensor([0] * 8 + [1] * 4)
    assert recovery_age(phase, episode).tolist() == [-1, -1, -1, 0, 1, 2, 3, 4, -1, -1, -1, -1]


def test_giving_up_to_retreat_starts_one_but_retreat_to_approach_does_not_start_another():
    phase = torch.tensor([A, D, R, R, A, D, G])
    assert recovery_age(phase, torch.zeros(7)).tolist() == [-1, -1, 0, 1, 2, 3, 4]
    # Door's normal start (approach, retreat, approach) is no recovery
    assert recovery_age(torch.tensor([A, R, A, D]), torch.zeros(4)).tolist() == [-1] * 4


def test_a_phase_drop_across_an_episode_boundary_is_no_recovery():
    phase = torch.tensor([A, D, G, A, D])
    episode = torch.tensor([0, 0, 0, 1, 1])
    assert recovery_age(phase, episode).tolist() == [-1] * 5


def test_a_second_recovery_restarts_the_count():
    phase = torch.tensor([A, D, A, D, A, D])
    assert recovery_age(phase, torch.zeros(6)).tolist() == [-1, -1, 0, 1, 0, 1]


def _phased(n_episodes: int = 3):
    return demos(n_episodes, 6, phase=[A, D, A, D, G, L])


def test_the_dataset_carries_the_ages_through_concat_and_fills_stores_without_phases():
    with_phase = BCDataset.from_source(_phased(), chunk_len=4)
    without = BCDataset.from_source(demos(2, 6), chunk_len=4)
    assert without.recovery is None
    assert with_phase.recovery.tolist() == [-1, -1, 0, 1, 2, 3] * 3
    both = BCDataset.concat([without, with_phase])
    assert both.recovery.tolist() == [-1] * 12 + [-1, -1, 0, 1, 2, 3] * 3


def test_the_weight_multiplies_only_the_first_recovery_len_frames():
    data = BCDataset.from_source(_phased(), chunk_len=4)
    assert _frame_weights(data, None, None, 1.0, 2) is None  # off: uniform
    w = _frame_weights(data, None, None, 5.0, 2)
    assert w.tolist() == [1, 1, 5, 5, 1, 1] * 3
    both = _frame_weights(data, [2, 1, 1, 1], None, 5.0, 2)
    task = data.frames["task_id"].reshape(-1)
    assert torch.equal(both, w * torch.where(task == 0, 2.0, 1.0).double())


def test_a_recovery_weight_on_data_without_phases_is_refused():
    with pytest.raises(ValueError, match="expert_phase"):
        _frame_weights(BCDataset.from_source(demos(), chunk_len=4), None, None, 3.0, 12)


@pytest.mark.parametrize("weight, length", [(0.0, 12), (-1.0, 12), (float("nan"), 12), (2.0, 0)])
def test_bad_recovery_options_are_refused_before_training(weight, length):
    opts = BCOptions(steps=1, batch_size=4, progress=False, recovery_weight=weight)
    opts.recovery_len = length
    with pytest.raises(ValueError, match="recovery_weight must be"):
        train_bc(CFG, BCDataset.from_source(_phased(), chunk_len=4), opts)


def _record_draws(monkeypatch) -> list:
    """Patches ``BCDataset.get`` to append every index batch training draws to the returned list."""
    drawn = []
    real = BCDataset.get

    def spy(self, idx):
        drawn.append(idx.clone())
        return real(self, idx)

    monkeypatch.setattr(BCDataset, "get", spy)
    return drawn


def test_the_weight_changes_which_frames_training_draws(monkeypatch):
    drawn = _record_draws(monkeypatch)
    data = BCDataset.from_source(_phased(), chunk_len=4)
    train_bc(CFG, data, BCOptions(steps=3, batch_size=64, progress=False, recovery_weight=50.0))
    idx = torch.cat(drawn)
    in_window = ((data.recovery >= 0) & (data.recovery < 12))[idx]
    # 12 of 18 frames are in a window at weight 50: about 99% of the draws
    assert in_window.float().mean() > 0.95


def test_dense_rows_see_every_token_and_block_and_the_others_stay_regularised(monkeypatch):
    from _tiny import tiny_vla_config
    from test_routable_bc import _z_of_loss
    from test_token_drop import _batch, _inputs

    from ac2vla_rl.models import DenseVLA

    torch.manual_seed(0)
    vla = DenseVLA(tiny_vla_config()).eval()
    batch = _batch(4)
    kw = dict(token_drop=1.0, token_keep=(0.3, 0.5), layer_drop=0.6, layer_drop_schedule="uniform")
    with torch.no_grad():
        full = vla.backbone_forward(*_inputs(vla, batch))
        z = _z_of_loss(vla, batch, monkeypatch, dense_rows=2, **kw)
        all_dense = _z_of_loss(vla, batch, monkeypatch, dense_rows=4, **kw)
    torch.testing.assert_close(z[2:], full[2:], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(all_dense, full, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(z[:2], full[:2], atol=1e-4)  # the rest lost tokens and blocks


@pytest.mark.parametrize("rows", [-1, 5, 1.5])
def test_dense_rows_outside_the_batch_are_refused(rows):
    from _tiny import tiny_vla_config
    from test_token_drop import _batch

    from ac2vla_rl.models import DenseVLA

    with pytest.raises(ValueError, match=r"dense_rows must be an integer in \[0, 4\]"):
        DenseVLA(tiny_vla_config()).loss(_batch(4), dense_rows=rows)


def test_recoveries_last_moves_the_window_frames_to_the_end_in_their_drawn_order():
    from ac2vla_rl.bc import recoveries_last, recovery_window

    data = BCDataset.from_source(_phased(), chunk_len=4)  # ages [-1, -1, 0, 1, 2, 3] per episode
    in_window = recovery_window(data, 2)
    assert in_window.tolist() == [False, False, True, True, False, False] * 3
    idx, rows = recoveries_last(torch.tensor([2, 0, 9, 5, 8, 3]), in_window)
    assert idx.tolist() == [0, 5, 2, 9, 8, 3] and rows == 4
    with pytest.raises(ValueError, match="expert's phase"):
        recovery_window(BCDataset.from_source(demos(), chunk_len=4), 2)


def test_without_regularising_recoveries_training_keeps_their_rows_dense(monkeypatch):
    from ac2vla_rl.models import DenseVLA

    seen = []
    real_get, real_loss = BCDataset.get, DenseVLA.loss

    def get(self, idx):
        seen.append({"in_window": ((self.recovery >= 0) & (self.recovery < 2))[idx]})
        return real_get(self, idx)

    def loss(self, batch, *args, **kw):
        seen[-1]["dense_rows"] = kw["dense_rows"]
        return real_loss(self, batch, *args, **kw)

    monkeypatch.setattr(BCDataset, "get", get)
    monkeypatch.setattr(DenseVLA, "loss", loss)
    data = BCDataset.from_source(_phased(), chunk_len=4)
    opts = BCOptions(steps=4, batch_size=8, progress=False, token_drop=0.5, layer_drop=0.3)
    opts.regularise_recovery, opts.recovery_len = False, 2
    train_bc(CFG, data, opts)
    assert sum(s["dense_rows"] for s in seen) > 0
    for s in seen:  # the window's frames, and only they, are the last dense_rows rows
        rows = s["dense_rows"]
        expected = [False] * (8 - rows) + [True] * rows
        assert s["in_window"].tolist() == expected
    seen.clear()
    train_bc(CFG, data, BCOptions(steps=2, batch_size=8, progress=False, token_drop=0.5))
    assert [s["dense_rows"] for s in seen] == [0, 0]  # the default regularises them too


def test_the_pretrain_flag_turns_off_regularising_recoveries():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    import pretrain

    assert pretrain.parse_args([]).bc.regularise_recovery is True
    assert pretrain.parse_args(["--no-regularise-recovery"]).bc.regularise_recovery is False


def test_foreshadowing_flags_the_frames_whose_chunk_reacts_to_an_unseen_move():
    from ac2vla_rl.bc import chunk_indices, foreshadowing

    # episode 0: 6 frames, moved on step 3; episode 1: moved on its first step (frame 6)
    moved = torch.tensor([0, 0, 0, 1, 0, 0, 1, 0, 0]).bool()
    index = chunk_indices(torch.tensor([0] * 6 + [1] * 3), 3)
    assert foreshadowing(moved, index).int().tolist() == [0, 0, 1, 1, 0, 0, 1, 0, 0]
    # a move on an episode's last step is seen by no frame of it, nor of the next episode
    last = torch.tensor([0, 0, 1, 0, 0]).bool()
    assert not foreshadowing(last, chunk_indices(torch.tensor([0, 0, 0, 1, 1]), 3)).any()


def _moved_demos():
    rb = demos(3, 6, phase=[A, D, A, D, G, L])
    td = rb.storage[: len(rb)]
    td["next", "perturbed"] = torch.tensor([0, 0, 1, 0, 0, 0] * 3).bool()[:, None]
    return td


def test_training_leaves_out_the_foreshadowing_frames_unless_told_not_to(monkeypatch):
    drawn = _record_draws(monkeypatch)
    data = BCDataset.from_source(_moved_demos(), chunk_len=4)
    assert data.foreshadow.int().tolist() == [1, 1, 1, 0, 0, 0] * 3
    train_bc(CFG, data, BCOptions(steps=3, batch_size=64, progress=False))
    assert not data.foreshadow[torch.cat(drawn)].any()
    drawn.clear()
    opts = BCOptions(steps=3, batch_size=64, progress=False, drop_foreshadowing=False)
    train_bc(CFG, data, opts)
    assert data.foreshadow[torch.cat(drawn)].float().mean() > 0.3  # half the frames, drawn


def test_concat_keeps_the_flags_and_stores_without_them_have_none():
    flagged = BCDataset.from_source(_moved_demos(), chunk_len=4)
    plain = BCDataset.from_source(demos(2, 6), chunk_len=4)
    assert plain.foreshadow is None
    both = BCDataset.concat([plain, flagged])
    assert both.foreshadow.int().tolist() == [0] * 12 + [1, 1, 1, 0, 0, 0] * 3
    assert _frame_weights(plain, None, None, drop_foreshadowing=True) is None  # nothing to drop
    w = _frame_weights(both, None, None, drop_foreshadowing=True)
    assert w.tolist() == [1.0] * 12 + [0, 0, 0, 1, 1, 1] * 3


def test_the_pretrain_flag_keeps_the_foreshadowing_frames():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    import pretrain

    assert pretrain.parse_args([]).bc.drop_foreshadowing is True
    assert pretrain.parse_args(["--no-drop-foreshadowing"]).bc.drop_foreshadowing is False
