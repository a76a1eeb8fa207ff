#!/usr/bin/env bash
# selection seeds 40000-40019, 20 episodes per row, two processes at a time
# usage: bash run.sh MODE REFRESH [TASK_A TASK_B]
cd "$(dirname "$0")"
m=$1; r=$2; a=${3:-PickPlaceCan}; b=${4:-Stack}
python kv_reuse.py $a $m $r 40000 20 ${a}_${m}$r.json > ${a}_${m}$r.log 2>&1 &
python kv_reuse.py $b $m $r 40000 20 ${b}_${m}$r.json > ${b}_${m}$r.log 2>&1 &
wait
