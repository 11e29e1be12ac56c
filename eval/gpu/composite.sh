#!/usr/bin/env bash
# Issue 15, "Real object appearance": GSMR-CNN's box/mask AP on real UMD_i objects pasted on
# procedural tables (sim.composite), for a model trained on the synthetic world only.
#   bash eval/gpu/composite.sh WORKDIR [UMD_I_ROOT] [SCENES] [SEED]
# WORKDIR: a train.gsmr run on this (warm) machine, e.g. /tmp/runs/recipe_adamw after
# eval/gpu/gsmr_recipe.sh. UMD_I_ROOT (default /tmp/UMD_i; carry a copy of
# ../shared/datasets/UMD_i, 18 MB) holds dataset/<category>_<NN>/. The composites (default
# 200 scenes, seed 0; a minute or two, one process) go to /tmp/composites_<SCENES>_<SEED> and are
# reused while the machine stays warm. Prints the groups' tables at score 0.05 (the goal:
# box AP50 >= 50) and 0.9, per-category AP50 and the goal line; JSON + PNG under $OUT/composite.
set -uo pipefail
WD=${1:?usage: bash eval/gpu/composite.sh WORKDIR [UMD_I_ROOT] [SCENES] [SEED]}
UMD=${2:-/tmp/UMD_i}; SCENES=${3:-200}; SEED=${4:-0}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|warp|EGL"; }
DIR=/tmp/composites_${SCENES}_${SEED}
git log -1 --format='commit %h %cd' 2>/dev/null; date; nvidia-smi --query-gpu=name --format=csv,noheader
t0=$(date +%s)
[ -f "$DIR/composite.json" ] || python -m sim.composite --umd "$UMD" --out "$DIR" --scenes "$SCENES" \
    --seed "$SEED" --sheet "$OUT/composite_sheet.png" || exit 2
echo "[composites at $(( $(date +%s) - t0 )) s]"
python -m eval.gsmr --workdir "$WD" --data "$DIR" --detection-only --no-progress --out "$OUT/composite" 2>&1 | quiet
echo "[done at $(( $(date +%s) - t0 )) s]"
