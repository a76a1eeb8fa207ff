# ruff: noqa
"""Gripper-toggle verification (a one-off experiment, not library code): the shipped router,
but a step whose executed action would switch the gripper (the sign of its last dimension
differs from the previous action's) is recomputed by the dense teacher on the same frame (all
tokens, all layers, a fresh chunk), and the dense chunk is executed; its FLOPs are counted. The
grasp diagnosis found every routed PickPlaceCan failure to be a gripper closing too far from the
can: this asks whether checking only the rare gripper switches closes the gap.

    python results/router_selection/gripper_verify/verify.py TASK MODE SEED EPISODES OUT.json

MODE: "verify" (the above) or "verify-cache" (also: the verified step's dense z and chunk
replace the pruned ones in the cache slot the step wrote, so later hits replay the dense chunk).
"""

import json, sys, time
import torch
import ac2vla_rl
from ac2vla_rl.eval import evaluate_success
from ac2vla_rl.policy import RoutedVLAPolicy
from ac2vla_rl.models.flops import gated_backbone_flops, head_flops

torch.set_num_threads(1)
task, mode, seed, episodes, out = (
    sys.argv[1],
    sys.argv[2],
    int(sys.argv[3]),
    int(sys.argv[4]),
    sys.argv[5],
)
pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
routed = pol.model
t = routed.teacher
cfg = t.config
S = {"steps": 0, "toggles": 0, "kept": 0, "on_hit": 0}
step = routed.step
dense_extra = None


def wrapped(pixels, proprio, task_id, **kw):
    global dense_extra
    o = step(pixels, proprio, task_id, **kw)
    S["steps"] += o.chunk.shape[0]
    prev = kw["prev_action"]
    first = kw["step_count"].reshape(-1) == 0
    tog = ((o.chunk[:, 0, -1] > 0) != (prev[:, -1] > 0)) & ~first
    if not bool(tog.any()):
        return o
    idx = tog.nonzero().reshape(-1)
    S["toggles"] += idx.numel()
    S["on_hit"] += int(o.hit.reshape(-1)[idx].sum())
    z = t.forward_z(pixels[idx], proprio[idx], task_id[idx])
    chunk = t.sample_actions(z, generator=kw.get("generator"), steps=kw.get("ddim_steps"))
    S["kept"] += int(((chunk[:, 0, -1] > 0) != (prev[idx, -1] > 0)).sum())
    if dense_extra is None:
        n = cfg.n_vision + t.text.lookup(task_id[:1])[1].sum() + 2
        dense_extra = float(
            gated_backbone_flops(cfg, torch.tensor([n]), cfg.n_layers)
        ) + head_flops(cfg, 1, kw.get("ddim_steps"))
    c2, z2, fl = o.chunk.clone(), o.z.clone(), o.flops.clone()
    c2[idx], z2[idx] = chunk.to(c2.dtype), z.to(z2.dtype)
    fl[idx] += dense_extra
    cache = o.cache
    if mode == "verify-cache" and cache is not None:
        # the slot this step wrote (request & miss) holds the pruned z and chunk: overwrite it
        wrote = (o.request.reshape(-1) & ~o.hit.reshape(-1))[idx]
        cache = cache._replace(z=cache.z.clone(), chunk=cache.chunk.clone())
        for e in idx[wrote].tolist():
            age = torch.where(cache.valid[e], cache.age[e], torch.full_like(cache.age[e], 10**9))
            slot = int(age.argmin())
            cache.z[e, slot] = z2[e].to(cache.z.dtype)
            cache.chunk[e, slot] = c2[e].to(cache.chunk.dtype)
    return o._replace(chunk=c2, z=z2, flops=fl, cache=cache)


routed.step = wrapped
t0 = time.time()
res = evaluate_success(pol, task, episodes, seed, progress=f"{task} {mode}")
res["verify"] = dict(S, mode=mode, toggle_share=S["toggles"] / max(S["steps"], 1))
res["flops_share_of_dense"] = res.get("flops_per_step", 0) / 728.7e6
json.dump(res, open(out, "w"), indent=1)
print(
    task,
    mode,
    res["successes"],
    "/",
    res["episodes"],
    "flops share",
    round(res["flops_share_of_dense"], 3),
    res["verify"],
    round(time.time() - t0),
    "s",
)
