#!/usr/bin/env bash
# OS-TOG on the GPU machine in one call (< 10 min), issue 13: Table V (affordance recognition
# on synthetic test scenes), Table VI simulated (MJX) and the per-stage speed split.
#   bash eval/gpu/ostog_tables.sh [RUN] [DATA] [IMAGES] [PRESENTATIONS] [SEG_THRESHOLD] [TRAIN_SECONDS]
# RUN: folder holding the sub-model workdirs RUN/segmenter, RUN/matcher, RUN/grasp_detector
#   (what eval/gpu/ostog_models.sh trains; default /tmp/ostog_models). A missing one is trained
#   here for TRAIN_SECONDS (default 100) when its entry point exists (train.segmenter,
#   train.grasp_detector, train.matcher), else the script stops and says which.
# DATA: a sim.make_dataset folder at 640x480 (default /tmp/syn2000; built with 2000 scenes if
#   absent); test scenes = its validation_0 split. IMAGES (default 60) test images for Table V,
#   PRESENTATIONS (default 400) (image, object, task) presentations for Table VI.
# SEG_THRESHOLD: segment confidence cut (default 0.5 for briefly trained models; OS-TOG's 0.9
#   is the library default). Writes JSONs and logs to $OUT (or ./gpu_out).
set -uo pipefail
RUN=${1:-/tmp/ostog_models}; DATA=${2:-/tmp/syn2000}; IMAGES=${3:-60}; PRES=${4:-400}
SEG=${5:-0.5}; TRAIN=${6:-100}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT" "$RUN"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep -vE "cuda_timer|Delay kernel|warp|EGL" | tr '\r' '\n' | grep -vE "^\s+[0-9]+/[0-9]+ images"; }
t0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null; git log --oneline -1
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes 2000 --seed 0 --workers 16 \
    --no-progress 2>&1 | quiet | tail -3
echo "[dataset $DATA at $(( $(date +%s) - t0 )) s]"
train_if_missing() {   # NAME MODULE ARGS...
  local name=$1 module=$2; shift 2
  [ -f "$RUN/$name/config.json" ] && { echo "[$name: $RUN/$name]"; return 0; }
  if ! python -c "import $module" 2>/dev/null; then
    echo "STOP: no $RUN/$name workdir and no $module to train one (run eval/gpu/ostog_models.sh first)"; exit 3
  fi
  python -m "$module" "$@" --data "$DATA" --workdir "$RUN/$name" --set train.max_train_seconds=$TRAIN \
      2>&1 | quiet | tail -8
  echo "[$name trained ${TRAIN}s at $(( $(date +%s) - t0 )) s]"
}
train_if_missing segmenter train.segmenter
train_if_missing grasp_detector train.grasp_detector
train_if_missing matcher train.matcher --config resnet50 --umd none
MODELS="--segmenter $RUN/segmenter --matcher $RUN/matcher --grasp-detector $RUN/grasp_detector --segment-threshold $SEG"
python -m eval.ostog_tables --data "$DATA" $MODELS --images "$IMAGES" --inter-refs 2 --speed \
    --out "$OUT/ostog_table_v.json" 2>&1 | quiet | tail -30
echo "[table V + speed at $(( $(date +%s) - t0 )) s]"
python -m eval.sim_trials --grasps ostog --workdir "$RUN" --score-threshold "$SEG" --data "$DATA" --trials "$PRES" --cpu-procs 16 \
    --cross-check 64 --out "$OUT/ostog_sim" --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -45
echo "[table VI at $(( $(date +%s) - t0 )) s]"
