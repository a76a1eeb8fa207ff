#!/usr/bin/env bash
# The wheel works from anywhere: build it from the package's sources, check that it ships the
# checkpoints, install it into a fresh venv that sees the same dependencies
# (--system-site-packages, --no-deps), then from /tmp import it from the venv, find the shipped
# weights and run a two-episode routed evaluation with the installed command only.
# Run alone (bash .ci/wheel_check.sh) or from .ci/run; everything it writes is in a temp dir.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
work=$(mktemp -d /tmp/ac2vla_wheel_check.XXXXXX)
trap 'rm -rf "$work"' EXIT

# build from a clean copy (no stale build/ folder in, none left in the source tree)
mkdir "$work/src"
tar --exclude=__pycache__ -cf - pyproject.toml README.md ac2vla_rl | tar -xf - -C "$work/src"
python -m pip wheel -q --no-deps -w "$work/wheel" "$work/src"
wheel=$(ls "$work"/wheel/ac2vla_rl-*.whl)
listing=$(python -m zipfile -l "$wheel")
for f in dense_teacher.pt router.pt visual_only_router.pt; do
  grep -q "ac2vla_rl/checkpoints/$f " <<<"$listing" || { echo "wheel lacks checkpoints/$f"; exit 1; }
done
echo "wheel $(basename "$wheel"): $(du -h "$wheel" | cut -f1), checkpoints included"

python -m venv --system-site-packages "$work/venv"
"$work/venv/bin/python" -m pip install -q --no-deps "$wheel"

cd /tmp
VENV="$work/venv" "$work/venv/bin/python" - <<'PY'
import os

import ac2vla_rl
from ac2vla_rl.policy.routed import resolve_router

print("ac2vla_rl from", ac2vla_rl.__file__)
assert ac2vla_rl.__file__.startswith(os.environ["VENV"]), "imported from outside the venv"
for name in ("DEFAULT_TEACHER", "DEFAULT_ROUTER", "DEFAULT_VISUAL_ONLY_ROUTER"):
    path = getattr(ac2vla_rl, name)
    print(name, path, os.path.exists(path))
    assert os.path.exists(path) and str(path).startswith(os.environ["VENV"]), name
assert resolve_router("default", ac2vla_rl.DEFAULT_TEACHER) == ac2vla_rl.DEFAULT_ROUTER
PY
"$work/venv/bin/ac2vla-evaluate" --mode routed --tasks Lift --episodes 2 --max-steps 10 \
  --workers 1 --out-dir "$work/eval"
test -f "$work/eval/Lift_sighted_ac2_routed.json" || { echo "no evaluation summary"; exit 1; }
echo "wheel check wall time: $(( $(date +%s) - start )) s"
