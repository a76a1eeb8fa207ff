#!/usr/bin/env bash
# The router with the token budget gate, results/router_budget/router.pt (make_router.py; its
# saved routing options: keep 0.4,
# tau_cache 0.2, cells, cache_max_age 3, hit_chunk "stored", tau_full chosen on the selection
# seeds, all layers by the gates) against the dense teacher: 50 seeded episodes per task on the
# teacher's reported seeds (10000-10049), the two alternating task by task, no ensembling.
set -e
cd "$(dirname "$0")/../.."
for task in Lift Stack PickPlaceCan Door; do
  python train/evaluate.py --mode dense --tasks $task --episodes 50 --workers 2 --out-dir results/router_eval_budget
  python train/evaluate.py --mode routed --router results/router_budget/router.pt --tasks $task \
    --episodes 50 --workers 2 --out-dir results/router_eval_budget
done
