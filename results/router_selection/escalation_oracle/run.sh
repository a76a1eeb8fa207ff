#!/usr/bin/env bash
# selection seeds 40000-40019, 20 episodes per row, two processes at a time
cd "$(dirname "$0")"
for thr in 0.02 0.03; do
  python oracle.py PickPlaceCan $thr 40000 20 ppc_thr$thr.json > ppc_thr$thr.log 2>&1 &
  python oracle.py Stack $thr 40000 20 stack_thr$thr.json > stack_thr$thr.log 2>&1 &
  wait
done
