"""The backbone seam holds: one executor runs every backbone pass, ``models/`` functions stay
short, and the executor's paths equal the computations they replaced."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _tiny import tiny_vla_config

from ac2vla_rl.models import DenseVLA
from ac2vla_rl.models.executor import Prune, run_backbone
from ac2vla_rl.models.routable import RoutableBackbone, RoutableVLA, check_routable

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ac2vla_rl"
#: where a loop over transformer blocks may live: the executor, and the DiT action head's own
#: blocks (the head is not the backbone)
BLOCK_LOOPS_ALLOWED = {"models/executor.py", "models/action_head.py"}


def _loops_over_blocks(path: Path) -> list[int]:
    """Line numbers of ``for`` statements iterating over something named ``blocks`` / ``layers``
    (``backbone.blocks``, ``model.layers``, ``enumerate(blocks)``, ``blocks[:p]``, ...)."""
    tree = ast.parse(path.read_text())
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.For):
            names = {n.id for n in ast.walk(node.iter) if isinstance(n, ast.Name)}
            names |= {n.attr for n in ast.walk(node.iter) if isinstance(n, ast.Attribute)}
            if names & {"blocks", "layers"}:
                lines.append(node.lineno)
    return lines


def test_no_backbone_loop_outside_the_executor():
    found = {}
    for sub in ("models", "distill", "policy"):  # where a backbone is run
        for path in sorted((PACKAGE / sub).rglob("*.py")):
            rel = str(path.relative_to(PACKAGE))
            if rel not in BLOCK_LOOPS_ALLOWED and _loops_over_blocks(path):
                found[rel] = _loops_over_blocks(path)
    assert not found, f"loops over backbone blocks outside the executor: {found}"
    assert _loops_over_blocks(PACKAGE / "models" / "executor.py")  # the check sees loops


def test_every_function_in_models_is_under_80_lines():
    long = []
    for path in sorted((PACKAGE / "models").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n >= 80:
                    long.append(f"{path.name}:{node.name} ({n} lines)")
    assert not long, long


def test_the_routed_step_reads_as_named_stages():
    from ac2vla_rl.models.routed import RoutedVLA

    src = Path(sys.modules[RoutedVLA.__module__].__file__).read_text()
    node = next(
        n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.FunctionDef) and n.name == "step"
    )
    assert node.end_lineno - node.lineno + 1 < 80
    calls = [c.func for c in ast.walk(node) if isinstance(c, ast.Call)]
    called = {f.attr for f in calls if isinstance(f, ast.Attribute)}
    assert {"front", "decide", "run_misses", "scatter_hits", "_head", "write_back_step"} <= called


def _dense_inputs(cfg, b: int = 3, seed: int = 0):
    vla = DenseVLA(cfg).eval()
    g = torch.Generator().manual_seed(seed)
    pixels = torch.randint(0, 256, (b, 3, 84, 84), generator=g, dtype=torch.uint8)
    V = vla.encode_vision(pixels)
    E, mask = vla.embed_text(torch.arange(b)[:, None] % 4)
    tokens, positions, kpm = vla.assemble(V, E, mask, torch.randn(b, 9, generator=g))
    return vla, V, tokens, positions, kpm


def test_the_dense_vla_implements_the_interface(tiny_config):
    vla = DenseVLA(tiny_config)
    assert isinstance(vla, RoutableVLA) and isinstance(vla.backbone, RoutableBackbone)
    check_routable(vla)
    with pytest.raises(ValueError, match="the backbone has 3 blocks; config.n_layers is 4"):
        DenseVLA(tiny_vla_config(n_layers=4), backbone=vla.backbone)


@torch.no_grad()
def test_the_executor_runs_the_dense_backbone_bit_for_bit():
    vla, _, tokens, positions, kpm = _dense_inputs(tiny_vla_config())
    h = tokens
    angles = vla.backbone.rope(positions, tokens.dtype)
    for block in vla.backbone.blocks:  # the dense computation, written out once here
        h = block(h, angles, kpm)
    expected = vla.backbone.ln_f(h)[:, -1]
    assert torch.equal(run_backbone(vla.backbone, tokens, positions, kpm).z, expected)
    assert torch.equal(vla.backbone(tokens, positions, kpm)[:, -1], expected)


@torch.no_grad()
def test_an_executed_layer_set_equals_bypassing_the_others():
    vla, _, tokens, positions, kpm = _dense_inputs(tiny_vla_config())
    gates = torch.tensor([[True, False, True]] * tokens.shape[0])
    by_set = run_backbone(vla.backbone, tokens, positions, kpm, layers=(0, 2)).z
    by_gates = run_backbone(vla.backbone, tokens, positions, kpm, layers=gates).z
    torch.testing.assert_close(by_set, by_gates, atol=1e-6, rtol=0)


@torch.no_grad()
def test_a_score_row_prune_keeps_the_tokens_the_readout_attends_to_most():
    vla, V, tokens, positions, kpm = _dense_inputs(tiny_vla_config())
    n_v = V.shape[1]
    run = run_backbone(vla.backbone, tokens, positions, kpm, prune=Prune(2, keep=10, n_vision=n_v))
    assert run.token_mask.sum(-1).tolist() == [10] * tokens.shape[0]
    assert run.scores.shape == (tokens.shape[0], n_v) and (run.scores.amax(-1) == 1).all()
    assert (run.n_tokens[:, 1] == run.n_tokens[:, 0] - (n_v - 10)).all()
    # the kept tokens are the top 10 of the score row
    top = run.scores.topk(10, dim=-1).indices
    assert torch.equal(run.token_mask.gather(1, top), torch.ones_like(top, dtype=torch.bool))


def test_key_weights_of_ones_equal_the_plain_backbone():
    vla, _, tokens, positions, kpm = _dense_inputs(tiny_vla_config())
    ones = torch.ones(tokens.shape[:2]) if kpm is None else kpm.float()
    with torch.no_grad():
        plain = run_backbone(vla.backbone, tokens, positions, kpm).z
        weighted = run_backbone(vla.backbone, tokens, positions, kpm, key_weights=ones).z
    torch.testing.assert_close(weighted, plain, atol=1e-5, rtol=0)


@pytest.mark.slow
def test_the_hf_llama_example_runs():
    pytest.importorskip("transformers")
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "route_hf_llama.py")],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    assert "forced-dense routed == dense: True" in res.stdout
    assert "cache hit [True, True]" in res.stdout
