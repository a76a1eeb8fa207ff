#!/usr/bin/env bash
# The shipped router with CogACT ensembling and cache_max_age 1 (chosen on the selection seeds
# 40000-40019, results/router_selection/ensemble*), against the ensembled dense teacher: 50 seeded
# episodes per task on the teacher's reported seeds (10000-10049), the two alternating task by task.
set -e
cd "$(dirname "$0")/../.."
for task in Lift Stack PickPlaceCan Door; do
  python train/evaluate.py --mode dense --ensemble --tasks $task --episodes 50 --workers 2 --out-dir results/router_eval_ensemble
  python train/evaluate.py --mode routed --ensemble --cache-max-age 1 --tasks $task --episodes 50 --workers 2 --out-dir results/router_eval_ensemble
done
