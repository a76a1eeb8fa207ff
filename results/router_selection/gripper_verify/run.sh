#!/usr/bin/env bash
# selection seeds 40000-40019, 20 episodes per row, two processes at a time
# usage: bash run.sh MODE [TASK_A TASK_B]
cd "$(dirname "$0")"
m=$1; a=${2:-PickPlaceCan}; b=${3:-Stack}
python verify.py $a $m 40000 20 ${a}_${m}.json > ${a}_${m}.log 2>&1 &
python verify.py $b $m 40000 20 ${b}_${m}.json > ${b}_${m}.log 2>&1 &
wait
