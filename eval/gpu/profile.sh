#!/usr/bin/env bash
# Issues 14 and 16: where the device time goes, before changing anything. One GPU call:
# GSMR-CNN training step (paper = ResNet-50 and quick = ResNet-18, batch 32, 480x640) and
# batch-1 detect, then one MJX trial batch, each traced with the JAX profiler and summed by
# kind / component / pass (eval.profile_summary). Prints the tables; traces + HLO to $OUT.
#   bash eval/gpu/profile.sh [MJX_BATCH] [SCENES]
set -uo pipefail
BB=${1:-8192}; SCENES=${2:-300}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
quiet() { grep --line-buffered -vE "cuda_timer|Delay kernel|mujoco_warp|EGL"; }
t0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader
for CFG in ${CFGS:-paper}; do
  python -m eval.bench_gsmr --config $CFG --batch-size 32 --steps 6 --no-torch --infer-iters 20 \
      --profile /tmp/prof_$CFG 2>&1 | quiet | grep --line-buffered -v '^{' | tail -75
  echo "[$CFG done at $(( $(date +%s) - t0 )) s]"
done
DATA=/tmp/syn$SCENES
python -m sim.make_dataset --out "$DATA" --scenes "$SCENES" --seed 0 --workers 16 --no-progress 2>&1 | quiet | tail -2
echo "[dataset at $(( $(date +%s) - t0 )) s]"
python eval/gpu/profile_mjx.py --data "$DATA" --split all --batch "$BB" --out /tmp/prof_mjx \
    --compile-cache /tmp/jax_cache 2>&1 | quiet | tail -60
echo "[mjx done at $(( $(date +%s) - t0 )) s]"
cd /tmp && tar czf "$OUT/profiles.tgz" --exclude='*.xplane.pb' prof_paper prof_quick prof_mjx 2>/dev/null
ls -la "$OUT"
