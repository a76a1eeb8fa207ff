#!/usr/bin/env bash
# Stack, 50 episodes on seeds 42000-42049 (used for nothing else): where the shipped router with
# hit_chunk "stored" loses to the teacher on the reported seeds (31/50 against 43/50), which
# evaluation-time option narrows the gap. Each row is one folder.
set -e
cd "$(dirname "$0")/../../.."
D=results/router_selection/stack_seeds42000
E="--tasks Stack --episodes 50 --seed 42000 --workers 2"
python train/evaluate.py --mode dense $E --out-dir $D/dense
python train/evaluate.py --mode routed $E --out-dir $D/stored_age3
python train/evaluate.py --mode routed --cache-max-age 2 $E --out-dir $D/stored_age2
python train/evaluate.py --mode routed --prune-after 1 $E --out-dir $D/stored_prune_after1
python train/evaluate.py --mode routed --tau-cache 1.0 $E --out-dir $D/stored_no_reuse
