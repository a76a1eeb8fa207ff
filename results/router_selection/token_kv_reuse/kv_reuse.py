# ruff: noqa
"""Token KV reuse on missed steps (a one-off experiment, not library code), VLA-Cache-style.

The shipped router, but on a missed step the 60 pruned vision tokens are not simply absent:
each layer's attention also sees their keys and values from the last step that computed them
(stored per env; RoPE was applied at their grid positions, which do not change). The 40 kept
tokens, the text, proprio and cognition tokens are computed fresh, and the kept tokens' keys and
values replace the stored ones. The store is filled by a dense step (all 100 tokens): the
first missed step of an episode, and any missed step where a pruned token's stored entry is
older than REFRESH env steps. The FLOPs count the dense steps in full and the extra attention
(QK and AV against the stored keys) of the others. It also records, on each missed step, the
relative squared error of z against the dense z on the same frame (not counted: diagnosis).

    python results/router_selection/token_kv_reuse/kv_reuse.py TASK MODE REFRESH SEED EPISODES OUT.json

MODE: "pruned" (the shipped router, errors recorded), "stale" (the KV reuse above) or
"rotate": no dense refresh after the episode's first missed step; instead, of the 40 computed
tokens, REFRESH are the pruned tokens with the oldest stored entries, the other 40 - REFRESH the
router's top-scored ones (so every step computes exactly 40 vision tokens).
"""

import json, sys, time
import torch
import torch.nn.functional as F
import ac2vla_rl
from ac2vla_rl.eval import evaluate_success
from ac2vla_rl.policy import RoutedVLAPolicy
from ac2vla_rl.models.compaction import compact, rope_align
from ac2vla_rl.models.flops import gated_backbone_flops
from ac2vla_rl.models.rope import apply_rope

torch.set_num_threads(1)
task, mode, refresh = sys.argv[1], sys.argv[2], float(sys.argv[3])
seed, episodes, out = int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
routed = pol.model
src = routed.source
orig = src.backbone
t = routed.teacher
cfg = t.config
D = cfg.d_model
S = {"k": None, "v": None, "age": None, "miss": 0, "dense": 0, "err": [], "err_pruned": []}


def blocks_dense_capture(V, E, text_mask, proprio):
    tokens, positions, kpm = t.assemble(V, E, text_mask, proprio)
    angles = t.backbone.rope(positions, tokens.dtype)
    h, ks, vs = tokens, [], []
    n_v = V.shape[1]
    for blk in t.backbone.blocks:
        x = blk.ln1(h)
        b, s, d = x.shape
        q, k, v = blk.attn.qkv(x).view(b, s, 3, blk.attn.n_heads, d // blk.attn.n_heads).unbind(2)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        q, k = apply_rope(q, angles), apply_rope(k, angles)
        am = None if kpm is None else kpm[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=am)
        h = h + blk.attn.proj(y.transpose(1, 2).reshape(b, s, d))
        h = h + blk.mlp(blk.ln2(h))
        ks.append(k[:, :, :n_v].clone())
        vs.append(v[:, :, :n_v].clone())
    return t.backbone.ln_f(h[:, -1]), ks, vs, tokens.shape[1]


def stale_z(V, E, text_mask, proprio, token_mask):
    packed = compact(V, token_mask)
    positions = rope_align(packed.index, packed.n_orig, E.shape[1])
    tokens, positions, kpm = t.assemble(packed.tokens, E, text_mask, proprio, positions)
    assert kpm is None and packed.valid is None
    angles = t.backbone.rope(positions, tokens.dtype)
    idx = packed.index[0]
    kk = idx.numel()
    pruned = (~token_mask[0]).nonzero().reshape(-1)
    h = tokens
    for l, blk in enumerate(t.backbone.blocks):
        x = blk.ln1(h)
        b, s, d = x.shape
        q, k, v = blk.attn.qkv(x).view(b, s, 3, blk.attn.n_heads, d // blk.attn.n_heads).unbind(2)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        q, k = apply_rope(q, angles), apply_rope(k, angles)
        ka = torch.cat((k, S["k"][l][:, :, pruned]), dim=2)
        va = torch.cat((v, S["v"][l][:, :, pruned]), dim=2)
        y = F.scaled_dot_product_attention(q, ka, va)
        h = h + blk.attn.proj(y.transpose(1, 2).reshape(b, s, d))
        h = h + blk.mlp(blk.ln2(h))
        S["k"][l][:, :, idx] = k[:, :, :kk]
        S["v"][l][:, :, idx] = v[:, :, :kk]
    n = tokens.shape[1]
    extra = cfg.n_layers * 4 * n * pruned.numel() * D
    return t.backbone.ln_f(h[:, -1]), n, extra, idx


def backbone(routed_, V, E, text_mask, proprio, token_mask, layer_mask):
    if token_mask is None:
        return orig(routed_, V, E, text_mask, proprio, token_mask, layer_mask)
    assert V.shape[0] == 1 and (layer_mask is None or bool(layer_mask.all()))
    S["miss"] += 1
    zd, ks, vs, n_full = blocks_dense_capture(V, E, text_mask, proprio)
    o = orig(routed_, V, E, text_mask, proprio, token_mask, layer_mask)
    rel = lambda z: float((z - zd).pow(2).sum() / zd.pow(2).sum())
    S["err_pruned"].append(rel(o.z))
    if mode == "pruned":
        return o
    if mode == "rotate" and S["k"] is not None:
        r = int(refresh)
        sc = S["scores"][0]
        n_keep = int(token_mask[0].sum())
        top = sc.topk(n_keep - r).indices
        m = torch.zeros_like(token_mask[0])
        m[top] = True
        age = S["age"].clone().double() + 1e-6 * sc.double()
        age[m] = -1
        m[age.topk(r).indices] = True
        token_mask = m[None]
    pruned = ~token_mask[0]
    need = S["k"] is None or (mode == "stale" and float(S["age"][pruned].max()) > refresh)
    if need:  # a dense step: fill the store
        S["dense"] += 1
        S["k"], S["v"] = ks, vs
        S["age"] = torch.zeros(cfg.n_vision)
        S["err"].append(0.0)
        fl = gated_backbone_flops(cfg, torch.tensor([n_full]), cfg.n_layers)
        return o._replace(z=zd, flops=fl.to(o.flops.dtype), token_mask=None)
    z, n, extra, idx = stale_z(V, E, text_mask, proprio, token_mask)
    S["age"][idx] = 0
    S["err"].append(rel(z))
    fl = gated_backbone_flops(cfg, torch.tensor([n]), cfg.n_layers) + extra
    if mode == "rotate":
        return o._replace(
            z=z, flops=fl.to(o.flops.dtype), token_mask=token_mask, token_scores=S["scores"]
        )
    return o._replace(z=z, flops=fl.to(o.flops.dtype))


src.backbone = backbone
orig_mask = src.token_mask


def token_mask_hook(routed_, scores):
    S["scores"] = scores
    return orig_mask(routed_, scores)


src.token_mask = token_mask_hook
step = routed.step


def wrapped(*a, **kw):
    if int(kw["step_count"].reshape(-1)[0]) == 0:
        S["k"] = S["v"] = S["age"] = None
    elif S["age"] is not None:
        S["age"] += 1
    return step(*a, **kw)


routed.step = wrapped
t0 = time.time()
res = evaluate_success(pol, task, episodes, seed, progress=f"{task} {mode} {refresh}")
q = lambda xs, p: float(torch.tensor(xs or [0.0]).quantile(p))
res["kv_reuse"] = {
    "mode": mode,
    "refresh": refresh,
    "missed_steps": S["miss"],
    "dense_steps": S["dense"],
    "zerr_mean": float(torch.tensor(S["err"] or [0.0]).mean()),
    "zerr_p50": q(S["err"], 0.5),
    "zerr_p90": q(S["err"], 0.9),
    "zerr_pruned_mean": float(torch.tensor(S["err_pruned"]).mean()),
    "zerr_pruned_p90": q(S["err_pruned"], 0.9),
}
res["flops_share_of_dense"] = res.get("flops_per_step", 0) / 728.7e6
json.dump(res, open(out, "w"), indent=1)
print(
    task,
    mode,
    refresh,
    res["successes"],
    "/",
    res["episodes"],
    "flops share",
    round(res["flops_share_of_dense"], 3),
    res["kv_reuse"],
    round(time.time() - t0),
    "s",
)
