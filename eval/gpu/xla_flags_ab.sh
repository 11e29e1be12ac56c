#!/usr/bin/env bash
# Issue 14: does the 40 % of a `paper` step outside the profiled ops (H200, 2026-12-24) shrink
# under XLA's GPU flags? One short GPU call: the same bench step (eval.bench_gsmr, synthetic
# batch already on the device) in a fresh process per XLA_FLAGS setting (flags are read once,
# at backend start), the default first and last so drift within the call shows.
#   bash eval/gpu/xla_flags_ab.sh [VARIANT] [BUDGET_S]
# VARIANT (default base: a 23 s cold compile on the H200; `all` took 108 s) of the `paper`
# config at batch 32, 10 timed steps. Settings:
#   default        (no flags)
#   no_cmdbuf      --xla_gpu_enable_command_buffer=          (no CUDA graphs at all)
#   cmdbuf_loops   --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL   (loops on the device:
#                  no host round trip per NMS / sampling iteration)
#   lhs            --xla_gpu_enable_latency_hiding_scheduler=true
#   default        again
# A flag this XLA does not know ends that process: its row then says so. Each process is held to
# the time left by `timeout`, not by bench_gsmr's own estimate (its prior of ~190 s for a cold
# `paper` start skipped settings 3-5 on the H100 on 2026-12-24, where a later process took 80 s). CONFIG=tiny BS=2 runs
# the flow on a CPU (where the GPU flags are unknown to the CPU backend, and ignored or fatal).
# Writes $OUT/xla_<n>_<setting>.json and prints images/s per setting with the ratio to the mean of the two defaults.
set -uo pipefail
VARIANT=${1:-base}; BUDGET=${2:-420}; CFG=${CONFIG:-paper}; BS=${BS:-32}
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
T0=$(date +%s); END=$((T0 + BUDGET))
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi: not a GPU machine"
SETTINGS=("default|" "no_cmdbuf|--xla_gpu_enable_command_buffer=" \
          "cmdbuf_loops|--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
          "lhs|--xla_gpu_enable_latency_hiding_scheduler=true" "default|")
n=0
for s in "${SETTINGS[@]}"; do
  name=${s%%|*}; flags=${s#*|}; n=$((n + 1))
  left=$((END - $(date +%s)))
  if [ "$left" -lt 60 ]; then echo "$n $name: skipped, $left s left of the budget"; continue; fi
  echo "== $n $name: XLA_FLAGS='$flags'"
  XLA_FLAGS="$flags" timeout $((left - 10)) python -m eval.bench_gsmr --config "$CFG" --batch-size "$BS" --steps 10 \
      --no-torch --variants "$VARIANT" --detect-variants "" \
      --json "$OUT/xla_${n}_$name.json" 2>&1 | grep --line-buffered -E "img/s|rror|nknown" | tail -3
  # a process that died (an unknown flag, a crash) still gets its row: "(no result)"
  [ -f "$OUT/xla_${n}_$name.json" ] || printf '{"xla_flags": "%s", "variants": []}\n' "$flags" > "$OUT/xla_${n}_$name.json"
  echo "   [$(( $(date +%s) - T0 )) s]"
done
python3 - "$OUT" <<'PY'
import json, sys
from pathlib import Path
rows = []
for f in sorted(Path(sys.argv[1]).glob("xla_*.json"), key=lambda p: int(p.stem.split("_")[1])):
    d = json.loads(f.read_text())
    v = d["variants"][0] if d.get("variants") else None
    if v is not None and "images_per_s" not in v:       # skipped or failed inside bench_gsmr
        v = None
    rows.append((f.stem.split("_", 2)[2], d.get("xla_flags", ""), v))
defaults = [v["images_per_s"] for n, _, v in rows if v and n == "default"]
base = sum(defaults) / len(defaults) if defaults else None     # both defaults: drift within the call
print(f"{'setting':14s} {'img/s':>8s} {'step ms med [p10-p90]':>24s} {'compile s':>9s} {'x dflt':>7s}  XLA_FLAGS")
for name, flags, v in rows:
    if not v:
        print(f"{name:14s} {'-':>8s}  (no result)  {flags}")
        continue
    st = v["step"]
    print(f"{name:14s} {v['images_per_s']:8.1f} {st['median_ms']:9.1f} [{st['p10_ms']:.1f}-{st['p90_ms']:.1f}]"
          f" {v['compile_s']:9.1f} {v['images_per_s'] / base if base else float('nan'):7.2f}  {flags}")
PY
echo "[done at $(( $(date +%s) - T0 )) s]"
