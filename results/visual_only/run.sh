#!/usr/bin/env bash
# The visual-only router (issue 14's `visual-only` row): the shipped router's three-stage recipe
# (checkpoints/ROUTER.md, "Data and training") with `--method visual-only`, i.e. a router without
# the action-context inputs a(t-1), step embedding and cache cue, at the same budgets.
# Each stage's flags are the shipped stage's (stage 1's routing options as they were then: no
# cells, no age limit, the paper's `decode`, and the cache key of a new router then: 16 hash bits
# and Quant(||Delta a||) up to 1.0; stage 2 keeps it, stage 3 coarsens it), then the router is re-saved with
# hit_chunk="stored", as the shipped one was (results/router_eval_stored/reship.py).
# Run from the repository root; RUNS (default runs/) receives the three run folders.
set -euo pipefail
RUNS=${RUNS:-runs}
COMMON=(--method visual-only --workers 2 --eval-episodes 0 --no-record)
python train/distill.py --out "$RUNS/vo_stage1" --tasks Lift Stack PickPlaceCan Door --rounds 4 \
    --frames-per-round 1600 --steps-per-round 300 --teacher-rounds 1 \
    --token-weighting none --cache-max-age none --hit-chunk decode \
    --hash-bits 16 --delta-max-norm 1.0 "${COMMON[@]}"
python train/distill.py --out "$RUNS/vo_stage2" --tasks Lift Stack PickPlaceCan Door --rounds 3 \
    --frames-per-round 1600 --steps-per-round 300 --teacher-rounds 1 \
    --init-router "$RUNS/vo_stage1/router.pt" --cache-max-age 2 --hash-bits none \
    --delta-max-norm none --hit-chunk decode "${COMMON[@]}"
python train/distill.py --out "$RUNS/vo_stage3" --tasks Lift Stack PickPlaceCan PickPlaceCan Door \
    --rounds 3 --frames-per-round 2000 --steps-per-round 300 --teacher-rounds 0 \
    --init-router "$RUNS/vo_stage2/router.pt" --hash-bits 8 --delta-max-norm 2.0 \
    --cache-max-age 3 --hit-chunk decode "${COMMON[@]}"
python - "$RUNS/vo_stage3/router.pt" <<'PY'
import sys

import torch

from ac2vla_rl import DEFAULT_TEACHER
from ac2vla_rl.policy import RoutedVLAPolicy

path = sys.argv[1]
policy = RoutedVLAPolicy.from_checkpoint(DEFAULT_TEACHER, path, hit_chunk="stored")
assert policy.routing.method == "visual-only", policy.routing
meta = {k: v for k, v in torch.load(path, weights_only=True)["metadata"].items() if k != "hash"}
meta["reshipped"] = "routing.hit_chunk set to 'stored' after distillation: results/visual_only/run.sh"
policy.save_router("results/visual_only/router.pt", metadata=meta)
print(policy.routing)
PY
