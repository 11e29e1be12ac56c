#!/usr/bin/env bash
# OS-TOG's two detectors on a synthetic dataset in one GPU call (< 10 min): render, train
# the class-agnostic segmenter and the oriented grasp detector for a fixed wall-clock
# budget each (train.max_train_seconds, compile included), evaluate both on the
# dataset's validation split and print OS-TOG's Table III layout.
#   bash eval/gpu/ostog_models.sh [SCENES] [MAX_SECONDS] [CONFIG] [STEPS] [EVAL_IMAGES]
# Defaults: 1000 scenes (2000 images, 80/20 by scene), MAX_SECONDS "190,110" (segmenter,
# grasp detector; one number: both), the
# `default` configs (ResNet-50-FPN, 480x640, bf16, batch 16), a 4000-step schedule (the
# time budget stops it first; the schedule's decay then never happens: say so when
# reporting), 200 evaluation images. Logs and summary JSONs go to $OUT (or ./gpu_out).
# The grasp detector is also evaluated with --candidate-score grasp (the same weights, one
# candidate per RoI scored 1 - P(invalid); an option, not OS-TOG's scoring).
# FAMILIES (default "segmenter grasp_detector"): train and evaluate only these, e.g. one per
# call where machines are often taken back mid-call (the dataset is rendered once per machine).
# SELECTION=N: also render a selection set (N scenes, seed 2, never the test seeds 0/1's
# validation split) and evaluate the grasp detector on its validation split with both candidate
# scorings, the reading that may choose the default scoring (the test-split A/B is an ablation).
set -uo pipefail
SCENES=${1:-1000}; MAXS=${2:-190,110}; CONFIG=${3:-default}; STEPS=${4:-4000}; NEVAL=${5:-200}
# On 2026-12-24 (H100) 130 s each gave the segmenter 244 steps and a 17 % recall, the
# grasp detector 1,217 steps and GA 70 %: the segmenter, OS-TOG's first stage, gets more.
SEG_S=${MAXS%%,*}; GRASP_S=${MAXS##*,}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|mujoco_warp|EGL|absl|DeprecationWarning|return _mask"; }
t0=$(date +%s)
stamp() { echo "[$1 at $(( $(date +%s) - t0 )) s]"; }
DATA=/tmp/ostog_syn$SCENES
nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1
git log -1 --format='commit %h %cd' 2>/dev/null
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 --no-progress 2>&1 | quiet | tail -2
stamp "dataset: $SCENES scenes"
for FAMILY in ${FAMILIES:-segmenter grasp_detector}; do
  WD=/tmp/runs/ostog_${FAMILY}_$CONFIG
  S=$SEG_S; [ "$FAMILY" = grasp_detector ] && S=$GRASP_S
  python -m train.$FAMILY --config "$CONFIG" --data "$DATA" --workdir "$WD" --steps "$STEPS" \
      --set train.max_train_seconds=$S --no-progress 2>&1 | quiet | tail -4
  cp "$WD/metrics.jsonl" "$OUT/metrics_$FAMILY.jsonl" 2>/dev/null
  python - "$WD/metrics.jsonl" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
if rows:
    f, l = rows[0], rows[-1]
    starts = [r["first_step_s"] for r in rows if "first_step_s" in r]     # one per run (resumes add one)
    print(f"  trained {l['step']} steps: loss {f['loss']:.3f} (step {f['step']}) -> {l['loss']:.3f}; "
          f"{l['images_per_s']:.0f} images/s at the end; first step (compile + first batch) after "
          + (", ".join(f"{s:.0f} s" for s in starts) or "(not logged)"))
EOF
  stamp "$FAMILY trained ($S s budget)"
  python -m eval.$FAMILY --workdir "$WD" --max-images "$NEVAL" --out "$OUT" 2>&1 | quiet | tail -6
  # the same weights with one candidate per RoI scored 1 - P(invalid): an option, not OS-TOG's
  [ "$FAMILY" = grasp_detector ] && python -m eval.grasp_detector --workdir "$WD" --max-images "$NEVAL" \
      --candidate-score grasp --out "$OUT" 2>&1 | quiet | tail -6
  if [ "$FAMILY" = grasp_detector ] && [ -n "${SELECTION:-}" ]; then
    SEL=/tmp/ostog_sel$SELECTION
    [ -f "$SEL/COMPLETE" ] || python -m sim.make_dataset --out "$SEL" --scenes "$SELECTION" --seed 2 --workers 16 \
        --no-progress 2>&1 | quiet | tail -1
    for SCORE in class grasp; do
      python -m eval.grasp_detector --workdir "$WD" --data "$SEL" --candidate-score $SCORE \
          --out "$OUT/selection" 2>&1 | quiet | tail -5
    done
    stamp "grasp_detector on the selection set ($SELECTION scenes, seed 2)"
  fi
  stamp "$FAMILY evaluated"
done
echo
echo "OS-TOG Table III (sub-models), synthetic validation split ($NEVAL images), $CONFIG configs, training budget (s) segmenter $SEG_S, grasp detector $GRASP_S"
python - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
read = lambda n: json.loads((out / n).read_text()) if (out / n).exists() else None
s, g = read("segmenter_summary.json"), read("grasp_detector_summary.json")
g2 = read("grasp_detector_summary_grasp.json")
print(f"{'':28s} {'ours':>8s}   paper (OCID / Cornell)")
if s:
    print(f"{'segmentation IoU (matched)':28s} {100 * s['mask_iou']:7.1f} %   93.0 %   "
          f"[{100 * s['recall']:.1f} % of {s['num_instances']} GT matched, {100 * s['precision']:.1f} % of detections]")
    print(f"{'segmentation mask AP':28s} {100 * s['mask_AP']:7.1f}     -        [AP50 {100 * s['mask_AP50']:.1f}]")
for name, x in (("grasp detector GA", g), ("  option: score 1-P(invalid)", g2)):
    if x:
        cover = (f"; {100 * x['covered']:.1f} % of {x['instances_with_grasps']} instances with a candidate, "
                 f"{100 * x['covered_correct']:.1f} % a correct one") if x.get("covered") is not None else ""
        print(f"{name:28s} {100 * x['GA']:7.1f} %   98.1 / 96.6 %   "
              f"[{100 * x['candidate_precision']:.1f} % of {x['num_candidates']} candidates correct{cover}]")
EOF
stamp done
