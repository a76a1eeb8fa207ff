"""Re-save checkpoints/router.pt with ``hit_chunk="stored"`` in its routing options.

The router's weights, config, hash calibration and distillation metadata are unchanged (checked
below); only the saved routing option changes, chosen on the selection seeds 40000-40019
(``results/router_selection/hit_chunk_stored_plain/``). Run from the repository root:

    python results/router_eval_stored/reship.py
"""

import torch

from ac2vla_rl import DEFAULT_ROUTER, DEFAULT_TEACHER
from ac2vla_rl.policy import RoutedVLAPolicy

before = torch.load(DEFAULT_ROUTER, weights_only=True)
policy = RoutedVLAPolicy.from_checkpoint(DEFAULT_TEACHER, hit_chunk="stored")
meta = {k: v for k, v in before["metadata"].items() if k != "hash"}
meta["reshipped"] = (
    "routing.hit_chunk set to 'stored' after distillation (weights unchanged): "
    "results/router_eval_stored/reship.py"
)
policy.save_router(DEFAULT_ROUTER, metadata=meta)
after = torch.load(DEFAULT_ROUTER, weights_only=True)
assert after["config"] == before["config"] and after["teacher"] == before["teacher"]
for k, v in before["state_dict"].items():
    assert torch.equal(after["state_dict"][k], v), k
for k in ("mean", "std"):
    assert torch.equal(after["metadata"]["hash"][k], before["metadata"]["hash"][k])
assert after["routing"]["hit_chunk"] == "stored"
print({k: v for k, v in after["routing"].items() if v != before["routing"].get(k)})
