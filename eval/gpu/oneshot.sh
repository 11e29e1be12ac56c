#!/usr/bin/env bash
# OS-TOG's one-shot parts on the GPU machine, in one call (issues 7, 12): build the
# synthetic scenes, train the object matcher (Table IV-style accuracies, synthetic and
# UMD_i), then the UMD_i affordance-transfer benchmark under the issue-12 protocol
# (untuned `affcorrs` preset, target mask gt / none [/ segmenter], empty-part rule skip):
# the trained trunk (`backbone`), the classical extractor's headline rows over 3 k-means
# seeds, its rotation/flip-search ablations, and the class-agnostic segmenter's mask row
# when SEG_WD names a `python -m train.segmenter` run (eval/gpu/ostog_models.sh makes
# /tmp/runs/ostog_segmenter_default).
#   bash eval/gpu/oneshot.sh [SCENES] [CONFIG] [MAX_TRAIN_SECONDS] [UMD_MAX_PAIRS] [UMD_I_ROOT]
# Writes results and logs to $OUT (or ./gpu_out). UMD_MAX_PAIRS=0: every pair.
set -uo pipefail
SCENES=${1:-2000}; CONFIG=${2:-resnet50}; MAXS=${3:-240}; PAIRS=${4:-0}; UMD=${5:-/tmp/UMD_i}
SEG_WD=${SEG_WD:-/tmp/runs/ostog_segmenter_default}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|warp|EGL"; }
DATA=/tmp/syn$SCENES
t0=$(date +%s)
git log -1 --format='commit %h %cd' 2>/dev/null; date
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 \
    --no-progress 2>&1 | quiet | tail -3
echo "[dataset: $SCENES scenes at $(( $(date +%s) - t0 )) s]"
WD=/tmp/runs/matcher_$CONFIG
python -m train.matcher --config "$CONFIG" --data "$DATA" --umd "$UMD" --workdir "$WD" \
    --set train.max_train_seconds=$MAXS --set data.workers=16 --no-progress 2>&1 | quiet | tail -30
cp "$WD/matcher_results.json" "$OUT/matcher_${CONFIG}_results.json" 2>/dev/null
cp "$WD/metrics.jsonl" "$OUT/matcher_${CONFIG}_metrics.jsonl" 2>/dev/null
echo "[matcher done at $(( $(date +%s) - t0 )) s]"
UMDI="python -m eval.umd_i --data $UMD --max-pairs $PAIRS --no-progress"
$UMDI --extractor backbone --extractor-arg workdir="$WD" --target-mask gt none --rotation-search both \
    --out "$OUT/umd_i_backbone_$CONFIG" 2>&1 | quiet | tail -40
echo "[umd_i backbone done at $(( $(date +%s) - t0 )) s]"
$UMDI --target-mask gt none --seeds 0 1 2 --out "$OUT/umd_i_classical_headline" 2>&1 | quiet | tail -40
echo "[umd_i classical headline done at $(( $(date +%s) - t0 )) s]"
$UMDI --target-mask gt --rotation-search both --flip-search both --seeds 0 1 2 \
    --out "$OUT/umd_i_classical_search" 2>&1 | quiet | tail -48
echo "[umd_i classical search ablations done at $(( $(date +%s) - t0 )) s]"
if [ -f "$SEG_WD/config.json" ]; then
  $UMDI --target-mask segmenter --segmenter-workdir "$SEG_WD" --seeds 0 1 2 \
      --out "$OUT/umd_i_classical_segmenter" 2>&1 | quiet | tail -24
  echo "[umd_i segmenter-mask row done at $(( $(date +%s) - t0 )) s]"
else
  echo "[no segmenter run at $SEG_WD: segmenter-mask row skipped]"
fi
