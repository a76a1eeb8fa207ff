"""Save the router with the token budget gate as results/router_budget/router.pt (measured,
not shipped: checkpoints/ROUTER.md, "The token budget gate").

That router is the shipped router (stage 3) plus the budget gate's head, which is the only part
trained by the stage-4 run of checkpoints/ROUTER.md (``--train-only budget``; its checkpoint is
``runs/router_budget2/router.pt``). The gate's threshold ``tau_full``, chosen on the selection
seeds 40000-40019 (``results/router_selection/budget_gate/``), is saved in its routing options.
This script checks that every weight but the head's, the hash calibration and the cache key
are bit-identical to the run's initial router. Run from the repository root:

    python results/router_eval_budget/make_router.py [TAU_FULL] [RUN_ROUTER]
"""

import sys

import torch

from ac2vla_rl import DEFAULT_TEACHER
from ac2vla_rl.policy import RoutedVLAPolicy

tau = float(sys.argv[1]) if len(sys.argv) > 1 else 0.7
run = sys.argv[2] if len(sys.argv) > 2 else "runs/router_budget2/router.pt"
trained = torch.load(run, weights_only=True)
# the router the run started from (the stage-3 router, without the head)
before = torch.load(trained["metadata"]["distill_options"]["init_router"], weights_only=True)
if "budget_head.weight" in before["state_dict"]:
    sys.exit("the run's initial router already has a budget gate: nothing to compare against")
policy = RoutedVLAPolicy.from_checkpoint(DEFAULT_TEACHER, run, tau_full=tau)
meta = {k: v for k, v in trained["metadata"].items() if k != "hash"}
OUT = "results/router_budget/router.pt"
meta["saved"] = f"routing.tau_full set to {tau}: results/router_eval_budget/make_router.py"
policy.save_router(OUT, metadata=meta)
after = torch.load(OUT, weights_only=True)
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
assert after["routing"]["tau_full"] == tau, routing
print("saved", OUT, "config changes", changed, "routing changes", routing)
