# ruff: noqa
"""How well router-side features predict which frames need every token (a one-off analysis,
not library code). On a distillation round's frames, the label is the shipped router's 40-token
z relative squared error > 0.02 against the teacher's; logistic regressions on different
features, fitted on frames of even episodes and scored on odd ones (AUC, and the share of
all label-positive frames caught when the top 20% of scored frames escalate)."""

import sys
from pathlib import Path
import torch
import ac2vla_rl
from ac2vla_rl.distill.trainer import _load_round
from ac2vla_rl.distill.gather import CUE, Z_TEACHER
from ac2vla_rl.distill.student import student_forward
from ac2vla_rl.policy import RoutedVLAPolicy
from ac2vla_rl.models.compaction import topk_mask

torch.set_num_threads(1)
folders = sys.argv[1:]
td = (
    torch.cat([_load_round(Path(f)) for f in folders])
    if len(folders) > 1
    else _load_round(Path(folders[0]))
)
pol = RoutedVLAPolicy.from_checkpoint(ac2vla_rl.DEFAULT_TEACHER, seed=0)
R = pol.model
feats = {k: [] for k in ("c", "sorted", "dropdiff", "task")}
errs = []
with torch.no_grad():
    for i in range(0, td.shape[0], 64):
        f = td[i : i + 64]
        out = student_forward(
            R,
            f["pixels"],
            f["proprio"].float(),
            f["task_id"].reshape(-1, 1),
            f["prev_action"].float(),
            f["step_count"].reshape(-1, 1),
            f[CUE].float(),
        )
        zt = f[Z_TEACHER].float()
        errs.append((out.z - zt).pow(2).sum(-1) / zt.pow(2).sum(-1))
        t = R.teacher
        V = t.encode_vision(f["pixels"])
        E, tm = t.embed_text(f["task_id"].reshape(-1, 1))
        r = R.route(
            V, E, tm, f["prev_action"].float(), f["step_count"].reshape(-1, 1), f[CUE].float()
        )
        feats["c"].append(r.c)
        feats["sorted"].append(r.token_scores.sort(-1, descending=True).values)
        m = topk_mask(r.token_scores, 0.4).float()[..., None]
        feats["dropdiff"].append((V * (1 - m)).sum(1) / (1 - m).sum(1) - (V * m).sum(1) / m.sum(1))
        feats["task"].append(torch.nn.functional.one_hot(f["task_id"].reshape(-1), 4).float())
err = torch.cat(errs)
F = {k: torch.cat(v) for k, v in feats.items()}
y = (err > 0.02).float()
ep = td["episode"].reshape(-1)
train, test = ep % 2 == 0, ep % 2 == 1
print(f"frames {len(y)}, positives {y.mean():.3f}")


def fit(X):
    X = (X - X[train].mean(0)) / (X[train].std(0) + 1e-6)
    w = torch.zeros(X.shape[1], requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200)

    def closure():
        opt.zero_grad()
        loss = (
            torch.nn.functional.binary_cross_entropy_with_logits(X[train] @ w + b, y[train])
            + 1e-2 * w.pow(2).sum()
        )
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        s = X[test] @ w + b
    yt = y[test]
    pos, neg = s[yt == 1], s[yt == 0]
    auc = (
        (pos[:, None] > neg[None]).float().mean().item() if len(pos) and len(neg) else float("nan")
    )
    k = int(0.2 * len(s))
    top = s.topk(k).indices
    caught = yt[top].sum().item() / max(yt.sum().item(), 1)
    return auc, caught


for name, X in [
    ("c", F["c"]),
    ("task", F["task"]),
    ("sorted scores", F["sorted"]),
    ("dropped-kept V", F["dropdiff"]),
    ("c + sorted", torch.cat((F["c"], F["sorted"]), 1)),
    ("c + dropped-kept V", torch.cat((F["c"], F["dropdiff"]), 1)),
    ("all", torch.cat((F["c"], F["sorted"], F["dropdiff"]), 1)),
]:
    auc, caught = fit(X)
    print(f"{name:22s} AUC {auc:.3f}  top-20% catches {caught:.2f} of the positives")
