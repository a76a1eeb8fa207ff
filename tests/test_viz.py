"""Rerun recordings (ac2vla_rl.viz): written from rollouts, read back with Rerun's own reader."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from _tiny import tiny_vla_config
from rerun.chunk import RrdReader
from tensordict import TensorDict

import ac2vla_rl
import ac2vla_rl.policy
from ac2vla_rl.models import DenseVLA
from ac2vla_rl.policy import DenseVLAPolicy, RoutedVLAPolicy, load_dense_vla
from ac2vla_rl.viz import (
    ENTITY_PATHS,
    STEP_ENTITY_PATHS,
    RerunLogger,
    log_rollout,
    make_blueprint,
    open_recording,
    token_colors,
    token_geometry,
    token_overlay,
)
from ac2vla_rl.viz.__main__ import main as viz_main
from ac2vla_rl.viz.record import load_rollout, make_policy, record, replay

TINY = tiny_vla_config(image_size=32)


def read_recording(path: Path) -> dict[str, dict[str, list]]:
    """entity path (no leading '/') -> {"step": [...], column: [...]} over the temporal chunks,
    rows in logging order (by Rerun row id)."""
    rows: dict[str, list[tuple[bytes, dict]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        if chunk.is_static or "step" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n != "log_time" and not n.startswith("rerun.")]
        columns = {n: batch.column(n).to_pylist() for n in names}
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        for i, row_id in enumerate(row_ids):
            rows[chunk.entity_path.lstrip("/")].append((row_id, {n: columns[n][i] for n in names}))
    out: dict[str, dict[str, list]] = {}
    for entity, entity_rows in rows.items():
        entity_rows.sort(key=lambda r: r[0])
        out[entity] = defaultdict(list)
        for _, row in entity_rows:
            for name, value in row.items():
                out[entity][name].append(value)
    return defaultdict(lambda: defaultdict(list), out)


def read_static(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> column -> values of the static chunks (styling, transforms)."""
    out: dict[str, dict[str, list]] = defaultdict(dict)
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if not name.startswith("rerun."):
                    out[chunk.entity_path.lstrip("/")][name] = batch.column(name).to_pylist()[-1]
    return out


def rerun_cli(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("rerun")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "rerun", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def synthetic_rollout(steps: int = 5, done_at: tuple[int, ...] = (), n_tokens: int = 16, seed=0):
    """A rollout as env.rollout stacks it: observation, policy outputs and ("next", ...)."""
    g = torch.Generator().manual_seed(seed)
    size = 32
    done = torch.zeros(steps, 1, dtype=torch.bool)
    for t in done_at:
        done[t] = True
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (steps, 3, size, size), generator=g, dtype=torch.uint8),
            "task_id": torch.zeros(steps, 1, dtype=torch.long),
            "action": torch.rand(steps, 7, generator=g) * 2 - 1,
            ("gates", "tokens"): torch.rand(steps, n_tokens, generator=g),
            ("route", "token_mask"): torch.rand(steps, n_tokens, generator=g) > 0.5,
            ("gates", "layers"): torch.rand(steps, 4, generator=g),
            ("route", "layer_mask"): torch.rand(steps, 4, generator=g) > 0.5,
            ("gates", "cache"): torch.rand(steps, 1, generator=g),
            ("route", "cache_request"): torch.rand(steps, 1, generator=g) > 0.5,
            ("route", "cache_hit"): torch.rand(steps, 1, generator=g) > 0.5,
            ("route", "flops"): torch.rand(steps, 1, generator=g) * 1e9,
            ("next", "done"): done,
            ("next", "success"): done.clone(),
        },
        [steps],
    )


def test_closed_loop_recording_holds_every_entity_path_at_every_step(tmp_path):
    """A live RerunLogger over RobosuiteEnv episodes of a DenseVLAPolicy: every documented
    per-step path has exactly one row at each of the 2 x 4 steps; episodes are text."""
    out = tmp_path / "run.rrd"
    policy = DenseVLAPolicy(config=TINY, seed=0)
    res = record("Lift", {"dense": policy}, episodes=2, out=out, max_steps=4, seed=3)
    assert res["dense"]["lengths"] == [4, 4]
    data = read_recording(out)
    for path in STEP_ENTITY_PATHS:
        assert sorted(data[path]["step"]) == list(range(8)), path
    texts = [t[0] for t in data["episode"]["TextLog:text"]]
    assert len(texts) == 4
    assert "lift the red cube" in texts[0] and "seed 3" in texts[0]
    assert "seed 4" in texts[2] and "end after 4 steps" in texts[3]
    assert sorted(data["camera/image"]["episode"]) == [0] * 4 + [1] * 4
    assert RrdReader(out).blueprints(), "the layout is stored with the recording"
    verify = rerun_cli("rrd", "verify", str(out))
    assert verify.returncode == 0, verify.stderr


def test_recorded_values_equal_the_rollout(tmp_path):
    """What the reader returns is the rollout's content: gates, counts, GFLOP, actions, images
    (flipped when asked) and the token heatmap/mask at patch resolution."""
    td = synthetic_rollout(steps=4)
    out = tmp_path / "run.rrd"
    log_rollout(td, out, flip_images=True)
    data = read_recording(out)
    order = np.argsort(data["gates/layers"]["step"])
    layers = np.array([data["gates/layers"]["Scalars:scalars"][i] for i in order])
    np.testing.assert_allclose(layers, td["gates", "layers"].numpy(), rtol=1e-6)
    bars = data["gates/layers_bar"]["BarChart:values"]
    assert len(bars) == 4
    kept = [data["route/tokens_kept"]["Scalars:scalars"][i][0] for i in order]
    assert kept == td["route", "token_mask"].sum(-1).tolist()
    run = [data["route/layers_run"]["Scalars:scalars"][i][0] for i in order]
    assert run == td["route", "layer_mask"].sum(-1).tolist()
    hits = [data["route/cache_hit"]["Scalars:scalars"][i][0] for i in order]
    assert hits == td["route", "cache_hit"].float().reshape(-1).tolist()
    gflop = [data["route/flops"]["Scalars:scalars"][i][0] for i in order]
    np.testing.assert_allclose(gflop, td["route", "flops"].reshape(-1).numpy() / 1e9, rtol=1e-6)
    p_cache = [data["gates/cache"]["Scalars:scalars"][i][0] for i in order]
    np.testing.assert_allclose(p_cache, td["gates", "cache"].reshape(-1).numpy(), rtol=1e-6)
    actions = np.array([data["action"]["Scalars:scalars"][i] for i in order])
    np.testing.assert_allclose(actions, td["action"].numpy(), rtol=1e-6)
    # no prev_action in the rollout: a(t-1) from the logged actions, zeros at the start
    prev = np.array([data["prev_action"]["Scalars:scalars"][i] for i in order])
    np.testing.assert_allclose(prev[0], 0.0)
    np.testing.assert_allclose(prev[1:], td["action"][:-1].numpy(), rtol=1e-6)

    t = 2
    row = order[t]
    image = np.array(data["camera/image"]["Image:buffer"][row][0], np.uint8).reshape(32, 32, 3)
    expected = td["pixels"][t].permute(1, 2, 0).numpy()[::-1]
    np.testing.assert_array_equal(image, expected)
    # token maps: grid x grid RGBA (4 x 4 here), flipped with the image, placed by a transform
    heat = np.array(data["camera/token_scores"]["Image:buffer"][row][0], np.uint8)
    expected = token_colors(td["gates", "tokens"][t])[::-1]
    np.testing.assert_array_equal(heat.reshape(4, 4, 4), expected)
    mask = np.array(data["camera/token_mask"]["Image:buffer"][row][0], np.uint8)
    expected = token_colors(td["route", "token_mask"][t])[::-1]
    np.testing.assert_array_equal(mask.reshape(4, 4, 4), expected)
    placement = read_static(out)
    for path in ("camera/token_scores", "camera/token_mask"):
        assert placement[path]["Transform3D:translation"] == [[0.0, 0.0, 0.0]]  # 32 = 4 x 8
        assert placement[path]["Transform3D:scale"] == [[8.0, 8.0, 1.0]]


def test_token_maps_are_placed_on_the_centrally_cropped_patch_grid(tmp_path):
    """84 px, 100 tokens: 8 px patches start 2 px in; flipped images move the offset."""
    td = synthetic_rollout(steps=1, n_tokens=100)
    td["pixels"] = torch.zeros(1, 3, 84, 84, dtype=torch.uint8)
    for flip in (False, True):
        out = tmp_path / f"flip{flip}.rrd"
        log_rollout(td, out, flip_images=flip)
        placement = read_static(out)["camera/token_scores"]
        assert placement["Transform3D:translation"] == [[2.0, 2.0, 0.0]]
        assert placement["Transform3D:scale"] == [[8.0, 8.0, 1.0]]
    td["pixels"] = torch.zeros(1, 3, 85, 85, dtype=torch.uint8)  # remainder 5: 2 above, 3 below
    out = tmp_path / "odd.rrd"
    log_rollout(td, out, flip_images=True)
    assert read_static(out)["camera/token_scores"]["Transform3D:translation"] == [[2.0, 3.0, 0.0]]


def test_token_overlay_puts_each_token_on_its_patch_of_the_centrally_cropped_grid():
    """84 px, 100 tokens: a 10 x 10 grid of 8 px patches over the central 80 x 80 pixels."""
    assert token_geometry(100, 84, 84) == (10, 8, 2, 2)
    scores = np.zeros(100)
    scores[23] = 1.0  # row 2, column 3
    heat = token_overlay(scores, 84, 84)
    assert (heat[:2, :, 3] == 0).all() and (heat[-2:, :, 3] == 0).all()  # crop border clear
    assert (heat[:, :2, 3] == 0).all() and (heat[:, -2:, 3] == 0).all()
    assert (heat[2:82, 2:82, 3] > 0).all()
    patch = heat[2 + 16 : 2 + 24, 2 + 24 : 2 + 32]
    assert (patch == patch[0, 0]).all()  # one colour per patch
    hot = np.argwhere((heat[..., :3] == heat[20, 30, :3]).all(-1))
    assert hot.min(0).tolist() == [18, 26] and hot.max(0).tolist() == [25, 33]
    mask = token_overlay(np.arange(100) != 23, 84, 84)
    dark = np.argwhere(mask[..., 3] > 0)
    assert dark.min(0).tolist() == [18, 26] and dark.max(0).tolist() == [25, 33]


def test_episodes_split_at_done_flags_with_start_and_end_text(tmp_path):
    td = synthetic_rollout(steps=5, done_at=(1, 4))
    out = tmp_path / "run.rrd"
    logger = log_rollout(td, out, seed=7)
    assert (logger.step, logger.episode) == (5, 1)
    data = read_recording(out)
    texts = [t[0] for t in data["episode"]["TextLog:text"]]
    assert len(texts) == 4 and "seed 7" in texts[0]
    assert texts[1] == "episode 0 end after 2 steps: success"
    assert texts[3] == "episode 1 end after 3 steps: success"
    episodes = dict(zip(data["action"]["step"], data["action"]["episode"], strict=True))
    assert [episodes[s] for s in range(5)] == [0, 0, 1, 1, 1]
    ep_steps = dict(zip(data["action"]["step"], data["action"]["episode_step"], strict=True))
    assert [ep_steps[s] for s in range(5)] == [0, 1, 0, 1, 2]
    prev = dict(
        zip(data["prev_action"]["step"], data["prev_action"]["Scalars:scalars"], strict=True)
    )
    np.testing.assert_allclose(prev[2], 0.0)  # reset: no previous action


def test_batched_rollout_logs_each_env_after_the_other(tmp_path):
    """A collector-style [B, T] rollout: env 1's steps follow env 0's on the step timeline."""
    td = torch.stack([synthetic_rollout(3, seed=0), synthetic_rollout(3, seed=1)])
    td.names = [None, "time"]
    out = tmp_path / "run.rrd"
    assert log_rollout(td, out).step == 6
    data = read_recording(out)
    for path in STEP_ENTITY_PATHS:
        assert sorted(data[path]["step"]) == list(range(6)), path
    order = np.argsort(data["action"]["step"])
    actions = np.array([data["action"]["Scalars:scalars"][i] for i in order])
    np.testing.assert_allclose(actions[3:], td[1]["action"].numpy(), rtol=1e-6)


def test_two_methods_share_a_recording_under_prefixes_with_aligned_episodes(tmp_path):
    """Dense and routed in one recording: each under its prefix, every path at every step,
    episode i of both starting at the same step; a compare tab plus one tab per method."""
    dense = DenseVLAPolicy(config=TINY, seed=0)
    routed = RoutedVLAPolicy(DenseVLA(TINY), mode="routed", keep_ratio=0.5, seed=0)
    out = tmp_path / "cmp.rrd"
    res = record("Lift", {"dense": dense, "routed": routed}, episodes=2, out=out, max_steps=3)
    assert res["routed"]["lengths"] == [3, 3]
    data = read_recording(out)
    for method in ("dense", "routed"):
        for path in STEP_ENTITY_PATHS:
            assert sorted(data[f"{method}/{path}"]["step"]) == list(range(6)), (method, path)
        assert len(data[f"{method}/episode"]["TextLog:text"]) == 4
    assert not any(p in data for p in ENTITY_PATHS), "unprefixed paths in a two-method recording"
    starts = {
        m: [
            s
            for s, t in zip(
                data[f"{m}/episode"]["step"], data[f"{m}/episode"]["TextLog:text"], strict=True
            )
            if "start" in t[0]
        ]
        for m in ("dense", "routed")
    }
    assert starts["dense"] == starts["routed"] == [0, 3]
    kept = data["routed/route/tokens_kept"]["Scalars:scalars"]
    assert all(k[0] in (0.0, 8.0) for k in kept), kept  # keep ratio 0.5 of 16, or a cache hit
    assert all(k[0] == 16.0 for k in data["dense/route/tokens_kept"]["Scalars:scalars"])


def test_cli_record_then_replay_of_the_stored_rollout_gives_the_same_paths(tmp_path, capsys):
    """`python -m ac2vla_rl.viz record` (the shipped teacher) writes a recording that
    `rerun rrd verify` accepts; replaying its stored rollout logs the same paths and steps."""
    out, rollouts = tmp_path / "run.rrd", tmp_path / "rollouts"
    argv = ["record", "--task", "Lift", "--mode", "dense", "--episodes", "2", "--max-steps", "2"]
    viz_main([*argv, "--out", str(out), "--save-rollouts", str(rollouts), "--threads", "1"])
    assert f"recording: {out}" in capsys.readouterr().out
    assert rerun_cli("rrd", "verify", str(out)).returncode == 0
    assert set(load_rollout(rollouts)) == {"dense"}
    replayed = tmp_path / "replay.rrd"
    assert viz_main([str(rollouts / "dense"), "--out", str(replayed)]) == {"rollout": 4}
    recorded, again = read_recording(out), read_recording(replayed)
    assert set(ENTITY_PATHS) <= set(recorded)  # read_recording is a defaultdict: check presence
    for path in ENTITY_PATHS:
        assert sorted(recorded[path]["step"]) == sorted(again[path]["step"]), path
    assert sorted(again["camera/image"]["step"]) == [0, 1, 2, 3]
    pt = tmp_path / "rollout.pt"
    torch.save(load_rollout(rollouts / "dense")["rollout"].to_tensordict(), pt)
    assert viz_main([str(pt)]) == {"rollout": 4}
    assert (tmp_path / "rollout.rrd").exists()


def test_replay_of_saved_rollouts_of_joined_modes_uses_path_safe_prefixes(tmp_path):
    """A saved "tokens+layers" run replays under the same prefix record() gave it."""
    dense = DenseVLAPolicy(config=TINY, seed=0)
    both = RoutedVLAPolicy(DenseVLA(TINY), mode="tokens+layers", keep_ratio=0.5, seed=0)
    rollouts = tmp_path / "rollouts"
    record(
        "Lift",
        {"dense": dense, "tokens+layers": both},
        episodes=1,
        out=tmp_path / "run.rrd",
        max_steps=2,
        save_rollouts=rollouts,
    )
    assert replay(rollouts, out=tmp_path / "again.rrd") == {"dense": 2, "tokens+layers": 2}
    data = read_recording(tmp_path / "again.rrd")
    assert sorted(data["tokens_layers/camera/image"]["step"]) == [0, 1]


def test_make_policy_builds_the_dense_teacher_or_the_routed_policy():
    dense = make_policy("dense")
    assert isinstance(dense, DenseVLAPolicy)
    assert dense.config == load_dense_vla(ac2vla_rl.DEFAULT_TEACHER).config
    routed = make_policy("tokens", keep_ratio=0.5)
    assert isinstance(routed, RoutedVLAPolicy) and routed.model.axes == {"tokens"}


def test_bad_inputs_raise_errors_that_say_what_is_accepted(tmp_path):
    with pytest.raises(ValueError, match="accepted modes: dense, routed"):
        make_policy("fast")
    with pytest.raises(ValueError, match="needs a routed mode"):
        make_policy("dense", router="router.pt")
    with pytest.raises(ValueError, match="perfect square"):
        token_overlay(np.ones(10), 32, 32)
    with pytest.raises(ValueError, match="does not fit"):
        token_geometry(100, 8, 8)
    with pytest.raises(ValueError, match="exactly one target"):
        open_recording()
    with pytest.raises(ValueError, match="needs a target"):
        RerunLogger()
    with pytest.raises(ValueError, match="entity-path segment"):
        RerunLogger(tmp_path / "a.rrd", method="dense/routed")
    with pytest.raises(ValueError, match="active tab"):
        make_blueprint(["dense", "routed"], active="fast")
    td = synthetic_rollout(steps=2)
    with RerunLogger(tmp_path / "b.rrd") as logger:
        with pytest.raises(ValueError, match="one env's step"):
            logger.log_step(td)
        bad = td[0].clone()
        bad["pixels"] = bad["pixels"].permute(1, 2, 0)
        with pytest.raises(ValueError, match=r"uint8 \[3, H, W\]"):
            logger.log_step(bad)
        with pytest.raises(ValueError, match="needs 'action'"):
            logger.log_step(td[0].exclude("action"))
        logger.log_step(td[0])
        with pytest.raises(ValueError, match="overlap"):
            logger.new_episode(start_step=0)
    with pytest.raises(TypeError, match="TensorDict rollout"):
        log_rollout({"action": torch.zeros(2, 7)}, tmp_path / "c.rrd")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="memmapped TensorDict folder"):
        load_rollout(tmp_path / "empty")
    with pytest.raises(FileNotFoundError):
        load_rollout(tmp_path / "missing")
