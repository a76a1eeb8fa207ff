#!/usr/bin/env bash
# The shipped router's closed-loop table: dense teacher and routed student, 50 seeded episodes per
# task on the teacher's reported seeds (10000-10049), the two methods alternating task by task.
set -e
cd "$(dirname "$0")/../.."
for task in Lift Stack PickPlaceCan Door; do
  python train/evaluate.py --mode dense --tasks $task --episodes 50 --workers 2 --out-dir results/router_eval
  python train/evaluate.py --mode routed --router checkpoints/router.pt --tasks $task --episodes 50 --workers 2 --out-dir results/router_eval
done
