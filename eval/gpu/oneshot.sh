#!/usr/bin/env bash
# OS-TOG's one-shot parts on the GPU machine, in one call (issue 7): build the synthetic
# scenes, train the object matcher (Table IV-style accuracies, synthetic and UMD_i), then
# the UMD_i affordance-transfer benchmark with the trained trunk (`backbone`) and the
# classical extractor's rotation/flip-search rows.
#   bash eval/gpu/oneshot.sh [SCENES] [CONFIG] [MAX_TRAIN_SECONDS] [UMD_MAX_PAIRS] [UMD_I_ROOT]
# Writes results and logs to $OUT (or ./gpu_out). UMD_MAX_PAIRS=0: every pair.
set -uo pipefail
SCENES=${1:-2000}; CONFIG=${2:-resnet50}; MAXS=${3:-240}; PAIRS=${4:-0}; UMD=${5:-/tmp/UMD_i}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep -vE "cuda_timer|Delay kernel|warp|EGL" | tr '\r' '\n' | grep -vE "^\s+[0-9]+/[0-9]+ transfers"; }
DATA=/tmp/syn$SCENES
t0=$(date +%s)
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 \
    --no-progress 2>&1 | quiet | tail -3
echo "[dataset: $SCENES scenes at $(( $(date +%s) - t0 )) s]"
WD=/tmp/runs/matcher_$CONFIG
python -m train.matcher --config "$CONFIG" --data "$DATA" --umd "$UMD" --workdir "$WD" \
    --set train.max_train_seconds=$MAXS --set data.workers=16 --no-progress 2>&1 | quiet | tail -30
cp "$WD/matcher_results.json" "$OUT/matcher_${CONFIG}_results.json" 2>/dev/null
cp "$WD/metrics.jsonl" "$OUT/matcher_${CONFIG}_metrics.jsonl" 2>/dev/null
echo "[matcher done at $(( $(date +%s) - t0 )) s]"
python -m eval.umd_i --data "$UMD" --extractor backbone --extractor-arg workdir="$WD" --rotation-search both \
    --flip-search off --max-pairs "$PAIRS" --out "$OUT/umd_i_backbone_$CONFIG" 2>&1 | quiet | tail -32
echo "[umd_i backbone done at $(( $(date +%s) - t0 )) s]"
python -m eval.umd_i --data "$UMD" --extractor classical --rotation-search both --flip-search both \
    --max-pairs "$PAIRS" --out "$OUT/umd_i_classical_search" 2>&1 | quiet | tail -40
echo "[umd_i classical done at $(( $(date +%s) - t0 )) s]"
