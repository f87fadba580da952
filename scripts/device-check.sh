#!/usr/bin/env bash
# Measure this project on a real GPU in one short run (under 10 minutes):
#   on the build machine:  scripts/device-prep.sh             (binaries into dist/)
#   on the GPU machine:    scripts/device-check.sh            (from the repository root, dist/ beside it)
# Writes one text file per step and summary.txt (the commit, each step's exit status and
# time) to $OUT (default ./device-out): the GPU and its drivers, `lanegcn info`, `lanegcn bench`
# at batch 4, 32 and 64 and on the CPU backend, the GEMM kernels' GFLOP/s, the per-kernel GPU
# time and memory of a batch-32 training step (with `info`'s estimate of that memory), the
# criterion kernel benchmarks and, when ../shared is there, the official fixture check on the
# GPU. Each step has its own time limit, so one hang
# cannot take the whole run, and a failing step does not stop the others. Needs no data: the
# bench builds AV1-sized synthetic scenes. ADAPTER=NAME picks the adapter, LANEGCN_DIST=DIR
# the binaries' folder, BUDGET=SECONDS the time limit of the whole run.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-device-out}
mkdir -p "$OUT"
B=${LANEGCN_DIST:-dist}
ADAPTER=${ADAPTER:-}
aa=()
# The examples read WGPU_ADAPTER_NAME, the CLI --adapter: both get the same choice.
if [ -n "$ADAPTER" ]; then
  aa=(--adapter "$ADAPTER")
  export WGPU_ADAPTER_NAME="$ADAPTER"
fi
# The whole script stays within BUDGET seconds (default 500):
# a step gets its own limit or what is left, whichever is less, and is skipped below 15 s.
BUDGET=${BUDGET:-500}
# A time limit without GNU timeout (macOS has none): the command in the background, a
# watchdog that kills it after $1 seconds. Plain bash 3.2 (no declare -A, no mapfile).
run_limited() { # seconds, command...
  local secs=$1
  shift
  "$@" &
  local pid=$!
  ( sleep "$secs" && kill -TERM "$pid" 2>/dev/null && sleep 5 && kill -KILL "$pid" 2>/dev/null ) &
  local dog=$!
  wait "$pid"
  local rc=$?
  kill "$dog" 2>/dev/null
  wait "$dog" 2>/dev/null
  return $rc
}
step() { # name, seconds, command...
  local name=$1 secs=$2
  shift 2
  local left=$((BUDGET - SECONDS))
  if [ "$left" -lt 15 ]; then
    echo "$name: skipped (budget spent)" | tee -a "$OUT/summary.txt"
    return
  fi
  [ "$secs" -gt "$left" ] && secs=$left
  local t0=$SECONDS
  run_limited "$secs" "$@" >"$OUT/$name.txt" 2>&1
  echo "$name: rc $? in $((SECONDS - t0)) s" | tee -a "$OUT/summary.txt"
}
cat "$B/COMMIT" >"$OUT/summary.txt" 2>/dev/null
step nvidia-smi 20 nvidia-smi
# Which Vulkan drivers the machine has (wgpu needs one for the GPU).
step vulkan-icds 10 ls -la /usr/share/vulkan/icd.d /etc/vulkan/icd.d
step info 60 "$B/lanegcn" info
# No hardware adapter (only software ones, or none): the figures would be meaningless, so
# stop here with the adapter list, unless ADAPTER names one on purpose.
if [ -z "$ADAPTER" ] && ! grep -q '^--device gpu: adapter 0' "$OUT/info.txt"; then
  echo "no hardware GPU adapter found; the adapters:" | tee -a "$OUT/summary.txt"
  grep -A20 '^adapters' "$OUT/info.txt" | tee -a "$OUT/summary.txt"
  exit 1
fi
# Training and forward throughput at batch 32 (the reference recipe's) of AV1-sized scenarios.
step bench-bs32 150 "$B/lanegcn" bench --device gpu "${aa[@]}" --batch-size 32 --steps 10 --json
step bench-bs32-table 120 "$B/lanegcn" bench --device gpu "${aa[@]}" --batch-size 32 --steps 5
# The big matmuls' GFLOP/s, both GEMM kernels, at batch-32 sizes (48,000 rows), to compare
# with the chip's fp32 peak (e.g. H100 SXM ~67 TFLOP/s, PCIe ~51).
step gemm-kernels 60 "$B/gemm_kernels" 48000
# Where a batch-32 training step's GPU time goes, kernel by kernel (timestamp queries).
step step-profile-bs32 90 "$B/gpu_step_profile" 128 32 6 4 2 av1
# The estimate of that step's memory (the same AV1-sized scenes), to hold against its pool figure.
step memory-estimate-bs32 60 "$B/lanegcn" info --batch-size 32
# Smaller and larger batches.
for bs in 4 64; do
  step "bench-bs$bs" 120 "$B/lanegcn" bench --device gpu "${aa[@]}" --batch-size "$bs" --steps 5 --json
done
# The same on the CPU backend of that machine, for the side-by-side figure.
step bench-cpu-bs32 150 "$B/lanegcn" bench --device cpu --batch-size 32 --steps 3 --json
# Per-kernel GFLOP/s and GB/s (criterion; a per-kernel GPU-time table at the end).
step gpu_kernels 200 "$B/gpu_kernels" --bench --noplot --warm-up-time 1 --measurement-time 2
# The official fixture, if the shared folder came along.
if [ -d ../shared/fixtures/official_lanegcn ]; then
  step reference-check-gpu 120 "$B/lanegcn" reference-check --fixture ../shared/fixtures/official_lanegcn --device gpu "${aa[@]}"
fi
# The step's counters (dispatches, copies, submissions, blocking read-backs, uploads, the
# deferred-sum flushes, host time, and FLOPs, bytes and dispatches per kernel family) at
# batch 32, into the summary.
if [ -f "$OUT/bench-bs32-table.txt" ]; then
  sed -n '/^train:/p;/^host:/p;/^per step/,$p' "$OUT/bench-bs32-table.txt" >>"$OUT/summary.txt"
fi
cat "$OUT/summary.txt"
