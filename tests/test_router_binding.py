"""A router is bound to the teacher weights it was distilled from: loading it onto another
teacher of the same config is refused with a message that says what to do."""

from __future__ import annotations

import pytest
import torch
from test_router import tiny_teacher

import ac2vla_rl
from ac2vla_rl.models.checkpoint import load_checkpoint
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy
from ac2vla_rl.policy.dense import dense_vla_from_dict
from ac2vla_rl.policy.routed import LEGACY_BINDINGS, _file_sha, load_router, weights_digest


def test_a_saved_router_records_its_teachers_weights_and_refuses_another(tmp_path):
    teacher, other = tiny_teacher(seed=0), tiny_teacher(seed=1)  # same config, other weights
    assert weights_digest(teacher) != weights_digest(other)
    DenseVLAPolicy(teacher).save_checkpoint(tmp_path / "a.pt")
    DenseVLAPolicy(other).save_checkpoint(tmp_path / "b.pt")
    RoutedVLAPolicy(teacher, seed=0).save_router(tmp_path / "r.pt")
    meta = load_checkpoint(tmp_path / "r.pt", "router")["metadata"]
    assert meta["teacher_weights"] == weights_digest(teacher)
    pol = RoutedVLAPolicy.from_checkpoint(tmp_path / "a.pt", router_path=tmp_path / "r.pt")
    assert pol.model.router is not None
    with pytest.raises(ValueError, match="distilled from another teacher .*--router none"):
        RoutedVLAPolicy.from_checkpoint(tmp_path / "b.pt", router_path=tmp_path / "r.pt")
    # without a digest to check against (a caller that passes none), the config decides
    load_router(tmp_path / "r.pt", other.config)


def test_the_shipped_routers_are_bound_to_the_shipped_teacher():
    data = load_checkpoint(ac2vla_rl.DEFAULT_TEACHER, "teacher")
    teacher = dense_vla_from_dict(data, ac2vla_rl.DEFAULT_TEACHER)
    digest = weights_digest(teacher)
    for path in (ac2vla_rl.DEFAULT_ROUTER, ac2vla_rl.DEFAULT_VISUAL_ONLY_ROUTER):
        assert LEGACY_BINDINGS[_file_sha(path)] == digest
        load_router(path, teacher.config, digest)
    with torch.no_grad():
        teacher.backbone.ln_f.weight.add_(1e-3)  # a fine-tune of the same architecture
    with pytest.raises(ValueError, match="distilled from another teacher"):
        load_router(ac2vla_rl.DEFAULT_ROUTER, teacher.config, weights_digest(teacher))
