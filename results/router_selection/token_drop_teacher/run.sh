#!/usr/bin/env bash
# The token-drop teacher (TEACHER, default /work/data/td/teacher_td.pt) on the selection seeds
# 40000-40019, 20 episodes per task: routed with the shipped router (no retraining; named,
# since "default" gives another teacher an untrained router), then dense.
# usage: bash run.sh [TEACHER] [TASKS...]
cd "$(dirname "$0")/../../.."
T=${1:-/work/data/td/teacher_td.pt}; shift || true
TASKS=${@:-PickPlaceCan Stack}
OUT=results/router_selection/token_drop_teacher
python train/evaluate.py --checkpoint "$T" --mode routed --router checkpoints/router.pt --tasks $TASKS --episodes 20 \
    --seed 40000 --workers 2 --out-dir $OUT/routed
python train/evaluate.py --checkpoint "$T" --tasks $TASKS --episodes 20 --seed 40000 \
    --workers 2 --out-dir $OUT/dense

# The teacher was made with (demos: train/collect.py --out /work/data/demos --episodes 100
# --workers 2, all four tasks; 1,000 steps took 1,493 s, 20-43 samples/s beside other work):
#   python train/pretrain.py --demos /work/data/demos --out /work/data/td/teacher_td.pt \
#       --train-checkpoint /work/data/td/train.pt --steps 1000 --checkpoint-every 200 \
#       --init-from checkpoints/dense_teacher.pt --lr 1e-4 --warmup-steps 50 --seed 4 \
#       --threads 2 --token-drop 0.5 --token-keep 0.3 0.9
