#!/usr/bin/env bash
# Host input A/B in one short GPU call: the segmenter's `default` config trained for
# MAX_SECONDS (compile included) from the tree in . and then from the tree in OLD (another
# commit's `git archive`), on the same rendered scenes; prints each run's training
# images/s and data_wait_fraction (share of wall time the loop waited for a batch).
#   OLD=../.snap_old bash eval/gpu/input_ab.sh [SCENES] [MAX_SECONDS]   (CONFIG=tiny: a CPU dry run)
# On 2026-12-24 the segmenter waited for input 48 % of the time at 168 images/s (H100);
# this checks packing the masks (gt_mask_bits) against the tree before it. The tree in . runs
# with the reference model implementations (REF_SET, the old tree's defaults; the speed
# switches came later), so the model step is the same; REF_SET= keeps its own config. The
# optimiser still differs (AdamW here, SGD there; --set cannot add SGD's momentum key): an
# elementwise update per parameter, small beside a ResNet-50-FPN step, but not zero.
set -uo pipefail
# 125 s per tree: the segmenter's first window (its compile) took 112 s on the H100
SCENES=${1:-300}; MAXS=${2:-125}; OLD=${OLD:-}; CONFIG=${CONFIG:-default}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
DATA=/tmp/ab_syn$SCENES; t0=$(date +%s)
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 \
    --no-progress 2>&1 | tail -1
df -h /dev/shm | tail -1
REF_SET=${REF_SET-"--set model.norm_impl=flax --set model.roi_align_impl=gather --set model.nms_impl=fixed_point --set model.proposal_topk=global"}
for TREE in "$PWD" ${OLD:+"$OLD"}; do
  WD=/tmp/runs/ab_$(basename "$TREE"); rm -rf "$WD"
  EXTRA=""; [ "$TREE" = "$PWD" ] && EXTRA=$REF_SET
  (cd "$TREE" && PYTHONPATH=/tmp/site:$TREE python -m train.segmenter --config "$CONFIG" --data "$DATA" --workdir "$WD" \
      --set train.max_train_seconds=$MAXS --set train.log_every=20 $EXTRA --no-progress 2>&1 | grep --line-buffered -E "finished|stopped|rror" | tail -2)
  python3 - "$WD/metrics.jsonl" "$TREE" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])][1:]    # the first window holds the compile
if rows:
    ips = sum(r["images_per_s"] for r in rows) / len(rows)
    dw = sum(r["data_wait_fraction"] for r in rows) / len(rows)
    split = "".join(f", {name} {100 * sum(r[k] for r in rows) / len(rows):.1f} %"
                    for k, name in (("data_copy_fraction", "of it the slot copy"),
                                    ("device_wait_fraction", "blocked on the device")) if k in rows[0])
    print(f"{sys.argv[2]}: {len(rows)} windows after the first: {ips:.1f} images/s, data wait {100 * dw:.1f} %{split}")
PY
  echo "[$(( $(date +%s) - t0 )) s]"
done
