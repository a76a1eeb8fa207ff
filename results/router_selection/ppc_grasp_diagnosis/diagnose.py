# ruff: noqa
"""Grasp-failure diagnosis of the routed policy on PickPlaceCan (a one-off experiment script, kept
with its logs; not part of the library).

    TASK=PickPlaceCan python results/router_selection/ppc_grasp_diagnosis/diagnose.py \
        routed 40000 40010 '{"keep_ratio": 0.9}'

Arguments: ``dense`` or a routed mode, the first and one-past-last seed, then JSON overrides of the
routing options, plus these experiment switches (monkeypatches of the loaded policy):
``"oracle"``: ``"attn_all"`` / ``"attn_late"`` (token scores replaced by the dense teacher's
cognition-token attention, mean over all layers / layers 3-5) or ``"loo"`` (by how much z moves
when each token alone is dropped); ``"phase": [keep_open, keep_closed]`` (the keep ratio chosen by
the sign of the previous action's gripper command); ``"phase_nocache": true`` (no reuse while
the gripper is open); ``"speed": v`` (the phase is "closed" when the previous translation command's
norm is at least ``v``). One line per episode: mean FLOPs share of dense (728.7 MFLOP), success,
length, how high the can was lifted, the first step the can was grasped, the eef-can distance at
its minimum and when the gripper first closed. Episodes are seeded as in ``evaluate_success``.
"""

import os, sys, torch, numpy as np, json
import ac2vla_rl
from ac2vla_rl.eval import make_eval_env
from ac2vla_rl.policy import RoutedVLAPolicy, DenseVLAPolicy

torch.set_num_threads(1)
task = os.environ.get("TASK", "PickPlaceCan")
mode = sys.argv[1]
seeds = range(int(sys.argv[2]), int(sys.argv[3]))
extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
SPEED = extra.pop("speed", None)
PNC = extra.pop("phase_nocache", False)
ORACLE = extra.pop("oracle", None)
PHASE = extra.pop("phase", None)
if mode == "dense":
    pol = DenseVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
else:
    pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, mode=mode, seed=0, **extra)
STASH = {}
oracle = extra.pop("oracle", None) if False else None
env = make_eval_env(task)
if getattr(pol, "needs_cache", False):
    env.append_transform(pol.cache_transform())
base = env.base_env._env
from ac2vla_rl.keys import FLOPS
from ac2vla_rl.models.compaction import topk_mask

FL = []
if PHASE:
    src = pol.model.source

    def tm(routed, scores):
        closed = STASH["prev"][..., -1] > 0
        if SPEED is not None:
            closed = STASH["prev"][..., :3].norm(dim=-1) >= SPEED
        return topk_mask(scores, PHASE[1] if bool(closed.any()) else PHASE[0])

    src.token_mask = tm
    if PNC:
        R2 = pol.model
        og = R2.gates

        def g2(*a):
            g = og(*a)
            closed = STASH["prev"][..., -1] > 0
            if SPEED is not None:
                closed = STASH["prev"][..., :3].norm(dim=-1) >= SPEED
            if not bool(closed.any()):
                g = g._replace(p_cache=torch.zeros_like(g.p_cache))
            return g

        R2.gates = g2
if ORACLE:
    R = pol.model
    T = R.teacher
    orig = R.gates

    def imp_attn(V, E, tm, proprio, layers):
        tokens, positions, kpm = T.assemble(V, E, tm, proprio)
        angles = T.backbone.rope(positions, tokens.dtype)
        h = tokens
        ws = []
        for i, blk in enumerate(T.backbone.blocks):
            a, w = blk.attn(blk.ln1(h), angles, kpm, last_scores=True)
            h = h + a
            h = h + blk.mlp(blk.ln2(h))
            if i in layers:
                ws.append(w[:, : V.shape[1]])
        return torch.stack(ws).mean(0)

    from ac2vla_rl.distill.student import keyweighted_z

    def imp_loo(V, E, tm, proprio):
        n = V.shape[1]
        z0 = T.backbone_forward(V, E, tm, proprio)
        w = 1 - torch.eye(n)
        zs = keyweighted_z(
            T,
            V.expand(n, -1, -1),
            E.expand(n, -1, -1),
            None if tm is None else tm.expand(n, -1),
            proprio.expand(n, -1),
            w,
            None,
        )
        return (zs - z0).pow(2).sum(-1)[None]

    def patched(V, E, tm, *a):
        if ORACLE == "loo":
            g = orig(V, E, tm, *a)
            return g._replace(token_scores=imp_loo(V, E, tm, STASH["proprio"]))
        g = orig(V, E, tm, *a)
        layers = {"attn_all": range(6), "attn_late": range(3, 6), "attn_l1": [1]}[ORACLE]
        return g._replace(token_scores=imp_attn(V, E, tm, STASH["proprio"], list(layers)))

    R.gates = patched
log = []


def wrapped(td):
    STASH["proprio"] = td["proprio"].reshape(1, -1)
    STASH["prev"] = td["prev_action"]
    out = pol(td)
    if FLOPS in out.keys(True):
        FL.append(float(out[FLOPS].sum()))
    can = (
        base.sim.data.body_xpos[base.obj_body_id["Can"]].copy()
        if task == "PickPlaceCan"
        else np.zeros(3)
    )
    eef = base.sim.data.site_xpos[base.robots[0].eef_site_id["right"]].copy()
    grasp = (
        base._check_grasp(
            gripper=base.robots[0].gripper, object_geoms=base.objects[base.object_id].contact_geoms
        )
        if task == "PickPlaceCan"
        else False
    )
    log.append((can, eef, grasp, float(out["action"][..., -1].reshape(-1)[0])))
    DUMP.append(out["action"].reshape(-1).numpy().copy())
    return out


res = []
DUMP = []
for s in seeds:
    env.set_seed(s)
    pol.reset_noise(s)
    log.clear()
    with torch.no_grad():
        td = env.rollout(300, wrapped, break_when_any_done=True)
    succ = bool(td["next", "success"].any())
    np.savez(
        f"/tmp/exp/dump_{mode}_{s}.npz",
        act=np.array(DUMP),
        dist=np.array([np.linalg.norm(l[0] - l[1]) for l in log]),
        eef=np.array([l[1] for l in log]),
        can=np.array([l[0] for l in log]),
    )
    DUMP.clear()
    cz = np.array([l[0][2] for l in log])
    g = [l[2] for l in log]
    first_grasp = next((i for i, x in enumerate(g) if x), None)
    d = np.array([np.linalg.norm(l[0] - l[1]) for l in log]) if log[0][1] is not None else None
    lifted = cz.max() - cz[0]
    grasp_steps = sum(bool(x) for x in g)
    # drops: grasp true -> false transitions
    drops = sum(1 for i in range(1, len(g)) if g[i - 1] and not g[i])
    gclose = [i for i, l in enumerate(log) if l[3] > 0]
    dfirst = d[gclose[0]] if gclose else -1
    fl = sum(FL) / max(len(FL), 1) / 728.7e6
    FL.clear()
    print(f"flops {fl:.3f}", end=" ")
    print(
        f"{mode} seed {s} succ {succ} len {td.shape[0]} lift {lifted:.3f} first_grasp {first_grasp} grasp_steps {grasp_steps} drops {drops} min_eef_can {d.min():.3f} argmin {d.argmin()} first_close {gclose[0] if gclose else None} d_at_close {dfirst:.3f} n_close {len(gclose)}",
        flush=True,
    )
