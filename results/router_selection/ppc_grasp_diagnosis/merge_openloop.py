# ruff: noqa
"""Open-loop z error of token merging variants on teacher-driven PickPlaceCan frames (one-off
experiment script; output in merge_openloop.txt). Run from the repository root."""

import sys, torch, math, time

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[3] / "benchmarks"))
from routed_cost import record
import ac2vla_rl
from ac2vla_rl.policy import RoutedVLAPolicy
from ac2vla_rl.models.compaction import (
    compact,
    rope_align,
    cell_sizes,
    cell_key_bias,
    topk_mask,
    _grid_distances,
)
from ac2vla_rl.models.layer_skip import run_gated_blocks

torch.set_num_threads(2)
task = sys.argv[1]
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 200
t0 = time.time()
frames = record(ac2vla_rl.DEFAULT_TEACHER, task, steps, 123)
print("recorded", len(frames), time.time() - t0, flush=True)
pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, mode="tokens", seed=0)
R = pol.model
t = R.teacher


def zvar(V, E, tm, proprio, mask, kind, keep_pos="kept"):
    n_text = E.shape[1]
    sizes = cell_sizes(mask)
    if kind == "merge_grid" or kind == "merge_sim" or kind == "merge_grid_half":
        b, n, d = V.shape
        if kind.startswith("merge_grid"):
            dist = _grid_distances(int(math.isqrt(n)), V.device)[None].masked_fill(
                ~mask[:, None, :], float("inf")
            )
            owner = dist.argmin(-1)
        else:
            Vn = torch.nn.functional.normalize(V, dim=-1)
            sim = Vn @ Vn.transpose(1, 2)
            sim = sim.masked_fill(~mask[:, None, :], float("-inf"))
            owner = sim.argmax(-1)
            sizes = torch.zeros(b, n).scatter_add_(1, owner, torch.ones(b, n))
        summ = torch.zeros_like(V).scatter_add_(1, owner[..., None].expand(b, n, d), V)
        merged = summ / sizes.clamp_min(1)[..., None]
        if kind == "merge_grid_half":
            merged = 0.5 * merged + 0.5 * V
        V = torch.where(mask[..., None], merged, V)
    packed = compact(V, mask)
    positions = rope_align(packed.index, packed.n_orig, n_text)
    tokens, positions, kpm = t.assemble(packed.tokens, E, tm, proprio, positions)
    attn = kpm
    if kind != "plain":
        bias = torch.zeros(tokens.shape[:2])
        kept = sizes.gather(1, packed.index)
        bias[:, : kept.shape[1]] = cell_key_bias(kept)
        attn = bias if kpm is None else bias.masked_fill(~kpm, float("-inf"))
    angles = t.backbone.rope(positions, tokens.dtype)
    h = run_gated_blocks(list(t.backbone.blocks), tokens, angles, attn, None)
    return t.backbone.ln_f(h[:, -1])


kinds = ["plain", "cells", "merge_grid", "merge_grid_half", "merge_sim"]
err = {k: [] for k in kinds}
aerr = {k: [] for k in kinds}
with torch.no_grad():
    for f in frames:
        px = f["pixels"][None]
        pr = f["proprio"][None]
        tid = f["task_id"][None]
        V = t.encode_vision(px)
        E, tm = t.embed_text(tid)
        prop = t.embed_proprio(pr) if False else pr
        z0 = t.forward_z(px, pr, tid)
        g = R.gates(
            V,
            E,
            tm,
            f["prev_action"][None],
            f["step_count"][None],
            f["action_delta_norm"][None],
            None,
            None,
        )
        mask = R.source.token_mask(R, g.token_scores)
        gen = torch.Generator().manual_seed(0)
        a0 = t.sample_actions(z0, generator=gen)
        for k in kinds:
            z = zvar(V, E, tm, pr, mask, k)
            err[k].append(((z - z0).pow(2).sum() / z0.pow(2).sum()).item())
            gen = torch.Generator().manual_seed(0)
            a = t.sample_actions(z, generator=gen)
            aerr[k].append((a - a0).abs().mean().item())
import statistics as st

for k in kinds:
    e = sorted(err[k])
    a = sorted(aerr[k])
    print(
        f"{task} {k:16s} zerr mean {st.mean(e):.4f} p90 {e[int(0.9 * len(e))]:.4f} max {e[-1]:.4f} | act mean {st.mean(a):.4f} p90 {a[int(0.9 * len(a))]:.4f} max {a[-1]:.4f}"
    )
