#!/usr/bin/env bash
# Issue 15: the GSMR-CNN training recipe, A/B at equal steps, then the chosen recipe trained
# on across back-to-back GPU calls (the workdirs in /tmp survive while the machine is warm).
#
#   bash eval/gpu/gsmr_recipe.sh ab [AB_STEPS] [SCENES] [TOTAL_STEPS]
#       renders the training data (seed 0), a selection set (seed 2, 100 scenes) and a test
#       set (seed 1, 200 scenes); trains `quick` image-wise with SGD (the paper's recipe) and
#       with AdamW for AB_STEPS steps each, from the same init and data order (the same
#       schedule as a TOTAL_STEPS run, so the winner continues it exactly), and evaluates
#       both on the SELECTION set (never the test set), AP at score 0.9 and 0.05 from one
#       prediction; with AB_TEST=1 also on the test set (the headline is the recipe the
#       selection set picks; the other's test figure is an ablation).
#   [SPLIT=object] [EVAL=none] bash eval/gpu/gsmr_recipe.sh continue RECIPE MAX_SECONDS [TOTAL_STEPS]
#       resumes /tmp/runs/recipe_RECIPE for at most MAX_SECONDS from the script's start
#       (its restore included; on a fresh machine it renders the training set (TRAIN_SCENES,
#       default 3000, seed 0) and the test set first, out of the same budget, and trains from
#       scratch), then
#       Tables I/II on the TEST set at the protocol threshold (0.9) and at 0.05, and the
#       simulated Table III (its grasps executed in MJX), and the real-object composite AP
#       when /tmp/UMD_i exists (eval/gpu/composite.sh). EVAL=none stops after training, so
#       a call in the middle of a chain spends its whole budget training (on 2026-12-24 the
#       evaluations took ~110 s after the first call's training and ~320 s after the second's).
# RECIPE is sgd, adamw or adamw_xview (adamw with half of the targets from the other view,
# data.target_mode=instance, data.target_other_prob=0.5). RECIPES="adamw adamw_xview" picks
# the recipes the `ab` mode compares (default "sgd adamw"); SEL_TABLE3=N adds N presentations of
# simulated Table III (cross-view targets) on the selection set to each. Evaluation JSONs and logs go to $OUT (or ./gpu_out).
# A CPU dry run of the whole flow (checks this script, not a result):
#   RECIPE_CONFIG=tiny SEL_SCENES=4 TEST_SCENES=4 TRIALS=8 bash eval/gpu/gsmr_recipe.sh ab 4 8 8
#   RECIPE_CONFIG=tiny TRIALS=8 bash eval/gpu/gsmr_recipe.sh continue adamw 60 8
#   RECIPE_CONFIG=tiny SEL_SCENES=4 TEST_SCENES=4 TRIALS=8 RECIPES="adamw adamw_xview" SEL_TABLE3=8 \
#       bash eval/gpu/gsmr_recipe.sh ab 4 8 8      (190 s on the 2-core CPU, 2026-12-24, from clean /tmp)
#   (and on a fresh machine, with no `ab` call before: add TRAIN_SCENES=8 TEST_SCENES=4; 139 s
#   on the 2-core CPU, 2026-12-23)
set -uo pipefail
MODE=${1:-ab}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|mujoco_warp|EGL|absl"; }
t0=$(date +%s)
stamp() { echo "[$1 at $(( $(date +%s) - t0 )) s]"; }
TRAIN=/tmp/recipe_train; SEL=/tmp/recipe_sel; TEST=/tmp/recipe_test
CONFIG=${RECIPE_CONFIG:-quick}; TRIALS=${TRIALS:-400}
SPLIT=${SPLIT:-image}   # `continue` only: SPLIT=object trains and evaluates object-wise (no Table III, no composites)

# The four switches that compute the same function, on in r18_adamw since 2026-12-24 (quick
# 456 -> 619 images/s on an H200); both recipes get them, so an A/B stays on one code path.
SPEED="--set model.norm_impl=fused --set model.roi_align_impl=gather_f32 --set model.nms_impl=packed --set model.proposal_topk=per_level"
recipe_args() {   # the recipes compared; everything else is the `quick` config
  case $1 in
    sgd)   echo "--set optim.name=sgd $SPEED" ;;            # lr 0.02, momentum 0.9, wd 1e-4, clip 5 (paper)
    adamw) echo "--set optim.name=adamw --set optim.lr=0.0002 --set optim.weight_decay=0.05 $SPEED" ;;   # = train/configs/gsmr_r18_adamw.py
    # adamw, half of the targets cut from another image of the same object (the scene's other
    # view), as simulated Table III and a user's own photo present it; the other half the
    # same-image cut of the paper's protocol
    adamw_xview) echo "$(recipe_args adamw) --set data.target_mode=instance --set data.target_other_prob=0.5" ;;
    *) echo "unknown recipe '$1' (sgd, adamw, adamw_xview)" >&2; exit 2 ;;
  esac
}

evaluate() {   # WORKDIR DATA NAME: Tables I/II at the protocol threshold (0.9 / 0.7) and at 0.05, one prediction
  python -m eval.gsmr --workdir "$1" --split "$SPLIT" --data "$2" --test-split all_0 \
      --out "$OUT/$3" --no-progress 2>&1 | quiet | grep --line-buffered -E "^(box|mask) |Table|queries|model:|threshold"
}

render() {   # DIR SCENES SEED, skipped when a complete copy is already there (a warm machine)
  [ -f "$1/COMPLETE" ] || python -m sim.make_dataset --out "$1" --scenes "$2" --seed "$3" --workers 16 \
      --no-progress 2>&1 | quiet | tail -1
  # every image of the separate-seed sets is evaluated
  [ "$3" = 0 ] || cat "$1/data_split/training_0.txt" "$1/data_split/validation_0.txt" > "$1/data_split/all_0.txt"
}

# a misspelt recipe stops here: inside $(recipe_args ...) its error would only end the subshell
if [ "$MODE" = ab ]; then CHECK=${RECIPES:-sgd adamw}; else CHECK=${2:-}; fi
for R in $CHECK; do recipe_args "$R" > /dev/null || exit 2; done
if [ "$MODE" = ab ]; then
  AB=${2:-1500}; SCENES=${3:-4000}; TOTAL=${4:-9000}; SPLIT=image   # the A/B is image-wise
  render $TRAIN "$SCENES" 0; render $SEL "${SEL_SCENES:-100}" 2; render $TEST "${TEST_SCENES:-200}" 1
  stamp data
  # decay_at scaled so the schedule is exactly that of a TOTAL-step run (no decay inside AB)
  DECAY=$(python -c "print(0.8 * $TOTAL / $AB)")
  for R in ${RECIPES:-sgd adamw}; do
    WD=/tmp/runs/recipe_$R
    python -m train.gsmr --config "$CONFIG" --split image --data $TRAIN --workdir $WD --steps "$AB" \
        $(recipe_args $R) --set optim.decay_at=$DECAY --set train.max_train_seconds=400 --no-progress \
        2>&1 | quiet | tail -3
    python - "$WD" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
r = rows[-1]
print(f"{sys.argv[1]}: step {r['step']}, loss {r['loss']:.4f}, {r.get('images_per_s', 0):.0f} img/s; "
      "loss at steps " + ", ".join(f"{x['step']}: {x['loss']:.3f}" for x in rows[::max(len(rows) // 6, 1)]))
EOF
    stamp "trained $R"
    evaluate $WD $SEL "sel_${R}"
    # SEL_TABLE3=N: also N presentations of simulated Table III on the selection set, whose
    # target is the object cut from the scene's other view (detected / false positives)
    [ "${SEL_TABLE3:-0}" -gt 0 ] && python -m eval.sim_trials --grasps gsmr --workdir $WD --data $SEL --split all \
        --trials "$SEL_TABLE3" --score-threshold 0.5 --cpu-procs 16 --cross-check 0 --out "$OUT/sel_table3_${R}" \
        --compile-cache /tmp/jax_cache 2>&1 | quiet | grep --line-buffered -E "total|unstable"
    # the test set too, in case no later call comes
    [ -n "${AB_TEST:-}" ] && evaluate $WD $TEST "test_${R}_step${AB}"
    stamp "evaluated $R"
  done
else
  R=${2:?recipe}; MAXS=${3:-300}; TOTAL=${4:-9000}
  WD=/tmp/runs/recipe_$R; [ "$SPLIT" = image ] || WD=/tmp/runs/recipe_${R}_$SPLIT
  # A machine that went cold since the `ab` call has no data: render it again (same seeds,
  # same files), so this mode alone is one whole run: render, train from scratch, evaluate.
  render $TRAIN "${TRAIN_SCENES:-3000}" 0; render $TEST "${TEST_SCENES:-200}" 1; stamp data
  # MAX_SECONDS counts from this script's start: a fresh machine's render comes out of the
  # training budget, so `continue X 500` under `timeout 585` still stops and checkpoints in time
  # (on 2026-12-25 a 66 s render plus a 500 s budget ran into the timeout, and the run resumed
  # from its step-7,000 checkpoint instead of the stop's)
  MAXS=$(( MAXS - ($(date +%s) - t0) )); [ "$MAXS" -ge 30 ] || MAXS=30
  python -m train.gsmr --config "$CONFIG" --split "$SPLIT" --data $TRAIN --workdir $WD --steps "$TOTAL" \
      $(recipe_args $R) --set train.max_train_seconds="$MAXS" --no-progress 2>&1 | quiet | tail -4
  cp $WD/metrics.jsonl "$OUT/metrics_${R}_$SPLIT.jsonl"
  stamp trained
  # EVAL=none: a call in the middle of a chain only trains (the next call evaluates)
  [ "${EVAL:-all}" = none ] && { echo "EVAL=none: no evaluation in this call"; exit 0; }
  evaluate $WD $TEST "test_${R}_$SPLIT"
  stamp evaluated
  [ "$SPLIT" = image ] || exit 0
  python -m eval.sim_trials --grasps gsmr --workdir $WD --data $TEST --split all --trials "$TRIALS" --score-threshold 0.5 \
      --cpu-procs 16 --cross-check 100 --out "$OUT/table3" --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -30
  stamp "table III"
  # real-object composites (carry .data/umd_i.tgz and unpack it to /tmp first; see eval/gpu/composite.sh)
  if [ -d /tmp/UMD_i ]; then bash eval/gpu/composite.sh $WD /tmp/UMD_i 200 0 2>&1 | tail -40; stamp composites
  else echo "no /tmp/UMD_i: composite AP not run"; fi
fi
