#!/usr/bin/env bash
# The token budget gate on the selection seeds 40000-40019, 20 episodes per task: the router
# distilled with the gate (ROUTER = its checkpoint), at the thresholds given (default 0.5).
# One folder per threshold: tau<T>/<task>_sighted_ac2_routed.json.
set -e
cd "$(dirname "$0")/../../.."
D=results/router_selection/budget_gate
ROUTER=${ROUTER:-runs/router_budget/router.pt}
for tau in ${TAUS:-0.5}; do
  python train/evaluate.py --mode routed --router "$ROUTER" --tau-full "$tau" \
    --episodes 20 --seed 40000 --workers 2 --out-dir $D/tau$tau
done
