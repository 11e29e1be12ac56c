#!/usr/bin/env bash
# GSMR-CNN accuracy on the synthetic default, image-wise then object-wise, in one GPU call
# (render, compile, train, evaluate; the second compile hits the persistent cache).
#   bash eval/gpu/gsmr_accuracy.sh [SCENES] [STEPS] [CONFIG] [MAX_SECONDS]
# Writes the evaluation JSONs and logs to $OUT (or ./gpu_out).
set -uo pipefail
SCENES=${1:-2500}; STEPS=${2:-1500}; CONFIG=${3:-quick}; MAXS=${4:-170}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
DATA=/tmp/syn$SCENES
t0=$(date +%s)
python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 --no-progress 2>&1 | grep --line-buffered -v EGL | tail -3
echo "dataset: $SCENES scenes in $(( $(date +%s) - t0 )) s"
for SPLIT in image object; do
  WD=/tmp/runs/gsmr_${CONFIG}_$SPLIT
  python -m train.gsmr --config "$CONFIG" --split $SPLIT --data "$DATA" --workdir "$WD" --steps "$STEPS" \
      --set train.max_train_seconds=$MAXS --no-progress 2>&1 | grep --line-buffered -vE "cuda_timer|Delay kernel" | tail -8
  cp "$WD/metrics.jsonl" "$OUT/metrics_$SPLIT.jsonl" 2>/dev/null
  python -m eval.gsmr --workdir "$WD" --split $SPLIT --data "$DATA" --max-images 400 --out "$OUT/eval_$SPLIT" \
      --no-progress 2>&1 | grep --line-buffered -vE "cuda_timer|Delay kernel" | tail -40
  echo "[$SPLIT done at $(( $(date +%s) - t0 )) s]"
done
