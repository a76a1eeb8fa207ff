"""Ship the router with the token budget gate as checkpoints/router.pt.

The new router is the previous shipped router (stage 3) plus the budget gate's head, which is
the only part trained by the stage-4 run of checkpoints/ROUTER.md (``--train-only budget``;
its checkpoint is ``runs/router_budget2/router.pt``). The gate's threshold ``tau_full``, chosen on
the selection seeds 40000-40019 (``results/router_selection/budget_gate/``), is saved in its
routing options. This script checks that every weight but the head's, the hash calibration
and the cache key are bit-identical to the previous router's. Run from the repository root:

    python results/router_eval_budget/ship.py [TAU_FULL] [RUN_ROUTER]
"""

import sys

import torch

from ac2vla_rl import DEFAULT_ROUTER, DEFAULT_TEACHER
from ac2vla_rl.policy import RoutedVLAPolicy

tau = float(sys.argv[1]) if len(sys.argv) > 1 else 0.7
run = sys.argv[2] if len(sys.argv) > 2 else "runs/router_budget2/router.pt"
before = torch.load(DEFAULT_ROUTER, weights_only=True)
trained = torch.load(run, weights_only=True)
policy = RoutedVLAPolicy.from_checkpoint(DEFAULT_TEACHER, run, tau_full=tau)
meta = {k: v for k, v in trained["metadata"].items() if k != "hash"}
meta["shipped"] = f"routing.tau_full set to {tau}: results/router_eval_budget/ship.py"
policy.save_router(DEFAULT_ROUTER, metadata=meta)
after = torch.load(DEFAULT_ROUTER, weights_only=True)
assert after["teacher"] == before["teacher"]
new = set(after["state_dict"]) - set(before["state_dict"])
assert new == {"budget_head.weight", "budget_head.bias"}, new
for k, v in before["state_dict"].items():
    assert torch.equal(after["state_dict"][k], v), k
for k in ("mean", "std"):
    assert torch.equal(after["metadata"]["hash"][k], before["metadata"]["hash"][k])
changed = {k: v for k, v in after["config"].items() if v != before["config"].get(k)}
assert set(changed) == {"budget_gate", "budget_bias_init"}, changed
routing = {k: v for k, v in after["routing"].items() if v != before["routing"].get(k)}
assert routing == {"tau_full": tau}, routing
print("shipped", DEFAULT_ROUTER, "config changes", changed, "routing changes", routing)
