#!/usr/bin/env bash
# Fresh machine to results in one command: set up, render the built-in blob scene, fit it, evaluate.
#   bash scripts/demo.sh [scene] [size] [views]     (defaults: blob 256 36, the bench setting)
# Outputs: out/<scene>-data (dataset), out/<scene>-run (reconstruction, metrics.json, eval/summary.html).
set -euo pipefail
cd "$(dirname "$0")/.."
SCENE=${1:-blob}
SIZE=${2:-256}
VIEWS=${3:-36}
bash scripts/setup.sh
python3 -m polsynth.cli render "scenes/$SCENE.xml" -o "out/$SCENE-data" --views "$VIEWS" \
  --width "$SIZE" --height "$SIZE" --spp 128
python3 -m polgs.cli fit "out/$SCENE-data" -o "out/$SCENE-run" --force   # a rerun of the demo refits
python3 -m polgs.cli eval "out/$SCENE-run" --gt "out/$SCENE-data"
echo "demo: done; open out/$SCENE-run/eval/summary.html"
