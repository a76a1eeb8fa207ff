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


def test_the_weight_changes_which_frames_training_draws(monkeypatch):
    drawn = []
    real = BCDataset.get

    def spy(self, idx):
        drawn.append(idx.clone())
        return real(self, idx)

    monkeypatch.setattr(BCDataset, "get", spy)
    data = BCDataset.from_source(_phased(), chunk_len=4)
    train_bc(CFG, data, BCOptions(steps=3, batch_size=64, progress=False, recovery_weight=50.0))
    idx = torch.cat(drawn)
    in_window = ((data.recovery >= 0) & (data.recovery < 12))[idx]
    # 12 of 18 frames are in a window at weight 50: about 99% of the draws
    assert in_window.float().mean() > 0.95
