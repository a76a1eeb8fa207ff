# ruff: noqa
"""Oracle per-step token budget (a one-off experiment, not library code): the shipped router,
but on a missed step whose 40-token feature z is far from the dense teacher's z on the same
frame (relative squared error above THR), the dense z (all 100 tokens) is used instead, and its
FLOPs are counted. It asks whether escalating the worst fraction of the missed steps to the full
token set recovers the teacher's closed-loop success; a learned budget gate could at best match
it.

    python results/router_selection/escalation_oracle/oracle.py TASK THR SEED EPISODES OUT.json
"""

import json, sys, time
import torch
import ac2vla_rl
from ac2vla_rl.eval import evaluate_success
from ac2vla_rl.policy import RoutedVLAPolicy

torch.set_num_threads(1)
task, thr, seed, episodes, out = (
    sys.argv[1],
    float(sys.argv[2]),
    int(sys.argv[3]),
    int(sys.argv[4]),
    sys.argv[5],
)
pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
src = pol.model.source
orig = src.backbone
STATS = {"miss": 0, "esc": 0, "err": []}


def backbone(routed, V, E, text_mask, proprio, token_mask, layer_mask):
    o = orig(routed, V, E, text_mask, proprio, token_mask, layer_mask)
    if token_mask is None or thr >= 1e9:
        return o
    d = orig(routed, V, E, text_mask, proprio, None, layer_mask)
    err = (o.z - d.z).pow(2).sum(-1) / d.z.pow(2).sum(-1)
    esc = err > thr
    STATS["miss"] += int(esc.numel())
    STATS["esc"] += int(esc.sum())
    STATS["err"] += err.tolist()
    if not bool(esc.any()):
        return o
    z = torch.where(esc[:, None], d.z, o.z)
    fl = torch.where(esc, d.flops, o.flops)
    tm = None if o.token_mask is None else o.token_mask
    return o._replace(z=z, flops=fl)


src.backbone = backbone
t0 = time.time()
res = evaluate_success(pol, task, episodes, seed, progress=f"{task} thr {thr}")
errs = torch.tensor(STATS["err"]) if STATS["err"] else torch.zeros(1)
res["oracle"] = {
    "thr": thr,
    "missed_steps": STATS["miss"],
    "escalated": STATS["esc"],
    "escalated_share_of_misses": STATS["esc"] / max(STATS["miss"], 1),
    "zerr_mean": float(errs.mean()),
    "zerr_p50": float(errs.quantile(0.5)),
    "zerr_p75": float(errs.quantile(0.75)),
    "zerr_p90": float(errs.quantile(0.9)),
}
res["flops_share_of_dense"] = res.get("flops_per_step", 0) / 728.7e6
json.dump(res, open(out, "w"), indent=1)
print(
    task,
    thr,
    res["successes"],
    "/",
    res["episodes"],
    "flops share",
    round(res["flops_share_of_dense"], 3),
    res["oracle"],
    round(time.time() - t0),
    "s",
)
