#!/usr/bin/env bash
# Peak resident set of a short training run streamed from a large cache, next to the same run
# on a small one, and what the data pipeline supplies from each. Not part of the test suite.
#
#   scripts/data-scale.sh [WORK_DIR] [LARGE_N] [STEPS]
#
# Builds synthetic:LARGE_N (default 50000, ~155 KB per scenario on disk) and synthetic:1000
# caches in WORK_DIR (default /tmp/lanegcn-data-scale), then trains a small model (so that a
# CPU step is quick; the data side is the paper's: 6 scales, full lane graphs) for STEPS steps
# (default 300) on each with the CPU backend, and runs `bench --data` on each (it prints the
# scenarios per second of wall time and per CPU second).
set -euo pipefail
work=${1:-/tmp/lanegcn-data-scale}
large=${2:-50000}
steps=${3:-300}
bin=${LANEGCN:-target/release/lanegcn}
mkdir -p "$work"
cat > "$work/small.toml" <<'TOML'
[model]
channels = 32
actor_widths = [16, 32, 32]
num_lane_blocks = 1
num_att_blocks = 1
TOML
echo "machine: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores; $(date -u)"
for n in 1000 "$large"; do
  c="$work/cache$n"
  if [ ! -f "$c/manifest.json" ]; then
    "$bin" preprocess --data "synthetic:$n" --out "$c" --replace
  fi
  du -sh "$c"
done
for n in 1000 "$large"; do
  echo "== bench --data cache:$work/cache$n"
  # Wall time and CPU time (on a shared machine the CPU time is the cost): 2, 1 and 0 workers.
  for w in 2 1 0; do
    "$bin" bench --data "cache:$work/cache$n" --batch-size 32 --batches 100 --data-workers "$w"
  done
  echo "== train $steps steps on cache:$work/cache$n"
  /usr/bin/time -f "max resident set: %M KiB, %e s" "$bin" train --device cpu \
    --data "cache:$work/cache$n" --config "$work/small.toml" --batch-size 8 \
    --max-steps "$steps" --log-every 100 --out "$work/run$n" 2>&1 | grep -v "^\s*epoch" | tail -4
done
