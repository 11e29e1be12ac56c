#!/usr/bin/env bash
# OS-TOG on the GPU machine in one call (< 10 min), issue 13: Table V (affordance recognition
# on synthetic test scenes), Table VI simulated (MJX) and the per-stage speed split.
#   bash eval/gpu/ostog_tables.sh [IMAGES] [PRESENTATIONS] [SEG_THRESHOLD] [MATCHER_SECONDS] [PRESET]
# Run it after eval/gpu/ostog_models.sh on the same warm machine: it reads that script's
# dataset and workdirs (override with DATA, SEG_WD, GRASP_WD, MATCHER_WD):
#   DATA=/tmp/ostog_syn1000  SEG_WD=/tmp/runs/ostog_segmenter_default
#   GRASP_WD=/tmp/runs/ostog_grasp_detector_default
#   MATCHER_WD=/tmp/runs/matcher_resnet50 (eval/gpu/oneshot.sh's) if it exists, else
#   /tmp/runs/ostog_matcher, trained here on DATA for MATCHER_SECONDS (default 90).
# A missing detector workdir is trained here for DET_SECONDS (default 100) with its `default`
# config (a missing dataset is rendered: 1000 scenes), which may not fit the 10 minutes: run
# ostog_models.sh first, or lower DET_SECONDS, MATCHER_SECONDS, IMAGES and PRESENTATIONS when a
# fresh machine must do it all in one call.
# IMAGES (default 60) test images (validation_0) for Table V; PRESENTATIONS (default 400)
# (image, object, task) presentations for Table VI. SEG_THRESHOLD: the segment confidence cut
# (default 0.5 for these briefly trained models; the library default is OS-TOG's 0.9).
# PRESET: AffCorrs preset of eval.umd_i (default affcorrs, the paper's untuned settings: the
# headline; synthetic_tuned is an option -- on ground-truth segments it helped intra-class
# and hurt inter-class, README). Until 2026-12-24 the default was synthetic_tuned. JSONs and logs -> $OUT.
# TABLE_V_SECONDS (default 150): Table V stops after the image during which this much time
# passed and says how many images it scored, so Table VI still fits the call.
# GRASP_THRESHOLD (default 0.5, OS-TOG's): grasp candidates kept above it, in Table V's speed
# run and Table VI; any other value is an ablation (2026-12-24, H100: 119 of 182 matched
# presentations had no candidate > 0.5 in the task region).
# GRASP_SCORE (default class, OS-TOG's): grasp; the grasp detector's candidates one per RoI at
# its best angle, scored 1 - P(invalid) (an option; the same weights). TABLE_V=0 skips Table V
# and the speed split (e.g. a second call that only re-runs Table VI with GRASP_SCORE=grasp).
# FLIP_SEARCH=1: the transfer also tries the mirrored reference (an option, off in OS-TOG;
# on ground-truth segments it added +0.018 / +0.013 IoU intra / inter, README).
# MATCHER_CONFIG (default resnet50): the config of a matcher trained here. A CPU dry run
# after `bash eval/gpu/ostog_models.sh 8 40 tiny 6 4` (checks the flow, not a result):
#   DATA=/tmp/ostog_syn8 SEG_WD=/tmp/runs/ostog_segmenter_tiny GRASP_WD=/tmp/runs/ostog_grasp_detector_tiny \
#   MATCHER_WD=/tmp/runs/ostog_matcher_tiny MATCHER_CONFIG=tiny bash eval/gpu/ostog_tables.sh 2 4 0.0 30
set -uo pipefail
IMAGES=${1:-60}; PRES=${2:-400}; SEG=${3:-0.5}; MSEC=${4:-90}; PRESET=${5:-affcorrs}
DATA=${DATA:-/tmp/ostog_syn1000}
SEG_WD=${SEG_WD:-/tmp/runs/ostog_segmenter_default}; GRASP_WD=${GRASP_WD:-/tmp/runs/ostog_grasp_detector_default}
if [ -z "${MATCHER_WD:-}" ]; then
  MATCHER_WD=/tmp/runs/ostog_matcher; [ -f /tmp/runs/matcher_resnet50/config.json ] && MATCHER_WD=/tmp/runs/matcher_resnet50
fi
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|mujoco_warp|EGL|absl|DeprecationWarning" | tr '\r' '\n' \
          | grep --line-buffered -vE "^\s+[0-9]+/[0-9]+ images"; }
t0=$(date +%s)
stamp() { echo "[$1 at $(( $(date +%s) - t0 )) s]"; }
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1
git log -1 --format='commit %h %cd' 2>/dev/null
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes 1000 --seed 0 --workers 16 \
    --no-progress 2>&1 | quiet | tail -2
stamp "dataset $DATA"
for pair in "segmenter:$SEG_WD" "grasp_detector:$GRASP_WD"; do
  FAMILY=${pair%%:*}; WD=${pair#*:}
  if [ ! -f "$WD/config.json" ]; then
    python -m train.$FAMILY --config default --data "$DATA" --workdir "$WD" --steps 4000 \
        --set train.max_train_seconds=${DET_SECONDS:-100} --no-progress 2>&1 | quiet | tail -4
    stamp "$FAMILY trained here (${DET_SECONDS:-100} s; not found at $WD)"
  fi
done
if [ ! -f "$MATCHER_WD/config.json" ]; then
  python -m train.matcher --config "${MATCHER_CONFIG:-resnet50}" --data "$DATA" --umd none --workdir "$MATCHER_WD" \
      --set train.max_train_seconds=$MSEC --no-progress 2>&1 | quiet | tail -12
  stamp "matcher trained here (${MSEC} s)"
fi
echo "sub-models: segmenter $SEG_WD, grasp detector $GRASP_WD, matcher $MATCHER_WD; segment threshold $SEG; grasp threshold ${GRASP_THRESHOLD:-0.5}; AffCorrs $PRESET; grasp candidate score ${GRASP_SCORE:-class}"
GT=${GRASP_THRESHOLD:-0.5}
GS=${GRASP_SCORE:-class}
MODELS="--segmenter $SEG_WD --matcher $MATCHER_WD --grasp-detector $GRASP_WD --segment-threshold $SEG --grasp-threshold $GT --grasp-candidate-score $GS --affcorrs-preset $PRESET${FLIP_SEARCH:+ --flip-search}"
if [ "${TABLE_V:-1}" != 0 ]; then
  python -m eval.ostog_tables --data "$DATA" $MODELS --images "$IMAGES" --inter-refs 2 --speed \
      --max-seconds "${TABLE_V_SECONDS:-150}" \
      --out "$OUT/ostog_table_v.json" 2>&1 | quiet | tail -30
  stamp "table V + speed"
fi
RUN=/tmp/runs/ostog_run; mkdir -p "$RUN"
FLIP=false; [ -n "${FLIP_SEARCH:-}" ] && FLIP=true
printf '{"segmenter": "%s", "matcher": "%s", "grasp_detector": "%s", "affcorrs_preset": "%s", "grasp_threshold": %s, "flip_search": %s, "grasp_candidate_score": "%s"}\n' \
    "$SEG_WD" "$MATCHER_WD" "$GRASP_WD" "$PRESET" "$GT" "$FLIP" "$GS" > "$RUN/ostog.json"
python -m eval.sim_trials --grasps ostog --workdir "$RUN" --score-threshold "$SEG" --data "$DATA" \
    --trials "$PRES" --cpu-procs 16 --cross-check 64 --out "$OUT/ostog_sim" 2>&1 | quiet | tail -45
stamp "table VI"
