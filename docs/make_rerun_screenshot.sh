#!/usr/bin/env bash
# Screenshot of the Rerun viewer for the README (docs/rerun_viewer.png), headless under Xvfb.
#
# Needs: apt-get install xvfb mesa-vulkan-drivers (Mesa's software Vulkan, lavapipe; the viewer
# uses wgpu, which finds it as a CPU adapter). Records a routed run of Lift, opens it in the
# native viewer on a virtual display and lets the viewer save its own screenshot and quit.
# The virtual screen is larger than the window so that the pointer (at the screen's centre)
# stays outside the window and shows no hover tooltip.
#
# Usage: bash docs/make_rerun_screenshot.sh [ROUTER_CHECKPOINT]
set -euo pipefail
cd "$(dirname "$0")/.."
out_dir=$(mktemp -d)
router=()
if [[ $# -ge 1 ]]; then router=(--router "$1"); fi
python -m ac2vla_rl.viz record --task Lift --mode routed "${router[@]}" --episodes 2 \
  --out "$out_dir/run.rrd"
WGPU_BACKEND=vulkan xvfb-run -a -s "-screen 0 7680x4320x24" \
  rerun "$out_dir/run.rrd" --window-size 1600x900 --screenshot-to "$out_dir/shot.png"
python - "$out_dir/shot.png" docs/rerun_viewer.png <<'PY'
import sys

from PIL import Image

image = Image.open(sys.argv[1]).convert("RGB")  # the viewer renders at 2 pixels per point
image.resize((image.width // 2, image.height // 2), Image.LANCZOS).save(sys.argv[2], optimize=True)
PY
echo "wrote docs/rerun_viewer.png"
