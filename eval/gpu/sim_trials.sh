#!/usr/bin/env bash
# Issues 5 and 16 on the GPU machine. Each mode fits one call (they share the dataset and the
# compile cache when the machine stays warm between them):
#   bash eval/gpu/sim_trials.sh gsmr [SCENES] [GSMR_STEPS] [CONFIG] [MAX_TRAIN_SECONDS] [PRESENTATIONS] [SCORE_THRESHOLD]
#       build scenes, train GSMR-CNN image-wise, then Table III (its grasps executed in MJX)
#   bash eval/gpu/sim_trials.sh gt [SCENES] [GT_TRIALS] [BENCH_BATCH]
#       label quality of N ground-truth grasps, then MJX vs 16-core CPU MuJoCo trials/s
#   bash eval/gpu/sim_trials.sh bench [SCENES] [BENCH_BATCH]
#       only the benchmark (its JSON also holds the MJX success of the ground-truth trials)
#   bash eval/gpu/sim_trials.sh speed [SCENES] [BATCHES] [WORKERS]
#       issue 16 in one call (< 10 min with SCENES=1000): renders the dataset (its wall time
#       = scenes/s of make_dataset), `python -m sim.bench` (1 worker and WORKERS, default
#       16,24: per-scene CPU by stage), then `python -m eval.sim_trials --benchmark` at
#       BATCHES (default 8192,32768, one padded layout) with the settings before this work
#       (--baseline-set: the 0.2 s hold) and the pair culls (--compare, batch 8192) side by
#       side on the same trials, and a one-step profile
#       (logs also in $OUT: sim_bench.log, trial_benchmark.log, speed/sim_benchmark.json)
#       SHORT=1 keeps only the culls beside the default (no baseline, sweep or profile).
#       OLD_SIM=<tree> also runs sim.bench --workers 16 from another tree (`git archive 9a8e017`:
#       before the scene-side levers, the same world), for a before/after on the same host
#       CPU dry run of the flow (not a result): COMPARE_BATCH=32 bash eval/gpu/sim_trials.sh speed 20 32 2
# Writes JSONs, pictures and logs to $OUT (or ./gpu_out).
set -uo pipefail
MODE=${1:-gt}; SCENES=${2:-2000}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|warp|EGL"; }
DATA=/tmp/syn$SCENES
t0=$(date +%s)
[ -f "$DATA/COMPLETE" ] || python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 \
    --no-progress 2>&1 | quiet | tail -3
echo "[dataset: $SCENES scenes at $(( $(date +%s) - t0 )) s]"
if [ "$MODE" = gsmr ]; then
  STEPS=${3:-1500}; CONFIG=${4:-quick}; MAXS=${5:-200}; PRES=${6:-400}
  THR=${7:+--score-threshold $7}   # default: the model config's detection threshold
  WD=/tmp/runs/gsmr_${CONFIG}_image
  python -m train.gsmr --config "$CONFIG" --split image --data "$DATA" --workdir "$WD" --steps "$STEPS" \
      --set train.max_train_seconds=$MAXS --no-progress 2>&1 | quiet | tail -6
  echo "[trained at $(( $(date +%s) - t0 )) s]"
  python -m eval.sim_trials --grasps gsmr --workdir "$WD" --data "$DATA" --trials "$PRES" $THR \
      --cpu-procs 16 --out "$OUT/gsmr" --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -45
  echo "[table III done at $(( $(date +%s) - t0 )) s]"
elif [ "$MODE" = speed ]; then
  BATCHES=${3:-8192,32768}; WORKERS=${4:-16,24}
  # SHORT=1: only what issue 16 still lacks (the culls' MJX-CPU agreement beside the default, and
  # sim.bench with OLD_SIM), without the old-trial baseline, the batch sweep and the profile,
  # which ran on 2026-12-24; the full flow (4 configurations x a 16-process cross-check of
  # ~80 s each) no longer fits one 10-minute call
  BENCH_EXTRA="--batch-sweep $BATCHES --baseline-set hold_s=0.2 --profile-step"
  [ -n "${SHORT:-}" ] && { BENCH_EXTRA=""; WORKERS=${4:-16}; }
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null; echo "$(nproc) CPUs"
  python -m sim.bench --scenes 160 --workers "$WORKERS" 2>&1 | quiet | tee "$OUT/sim_bench.log" | tail -20
  echo "[sim.bench done at $(( $(date +%s) - t0 )) s]"
  if [ -n "${OLD_SIM:-}" ]; then
    # the same host, the tree before the scene-side levers of 2026-12-24 (a `git archive
    # 9a8e017`: before bf32e5d's labels and b7e8f7e's encoding; the same VERSION 2 world and
    # bytes): the before/after of sim.bench on one machine
    (cd "$OLD_SIM" && PYTHONPATH=/tmp/site:$PWD python -m sim.bench --scenes 160 --workers 16 2>&1 | quiet \
        | tee "$OUT/sim_bench_old.log" | tail -12)
    echo "[sim.bench of $OLD_SIM done at $(( $(date +%s) - t0 )) s]"
  fi
  # baseline = the trial settings of the H100 run of 2026-12-13 (4,533 trials/s at 8192: a 0.2 s
  # hold); compare1/2 = MJX's pair cull to the 12 / 8 nearest pairs per collision function
  python -m eval.sim_trials --benchmark --data "$DATA" --batch "${COMPARE_BATCH:-8192}" --layout-groups 1 \
      --compare physics.max_geom_pairs=12 --compare physics.max_geom_pairs=8 $BENCH_EXTRA \
      --cpu-procs 16 --out "$OUT/speed" --compile-cache /tmp/jax_cache 2>&1 | quiet \
      | tee "$OUT/trial_benchmark.log" | tail -60
  echo "[trial benchmark done at $(( $(date +%s) - t0 )) s]"
elif [ "$MODE" = bench ]; then
  python -m eval.sim_trials --benchmark --data "$DATA" --batch "${3:-8192}" --cpu-procs 16 --out "$OUT/bench" \
      --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -12
  echo "[benchmark done at $(( $(date +%s) - t0 )) s]"
else
  GT=${3:-4000}; BB=${4:-8192}
  python -m eval.sim_trials --grasps gt --data "$DATA" --trials "$GT" --cpu-procs 16 --cross-check 256 \
      --out "$OUT/gt" --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -45
  echo "[label quality done at $(( $(date +%s) - t0 )) s]"
  python -m eval.sim_trials --benchmark --data "$DATA" --batch "$BB" --cpu-procs 16 --out "$OUT/bench" \
      --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -12
  echo "[benchmark done at $(( $(date +%s) - t0 )) s]"
fi
