#!/usr/bin/env bash
# Memory and speed of streaming a large cache, next to a small one. Not part of the test suite
# (the large cache is a few GB and takes tens of minutes to build on two cores).
#
#   scripts/data-scale.sh [WORK_DIR] [LARGE_N] [STEPS]
#
# Builds synthetic:1000 and synthetic:LARGE_N (default 200000, about 16 KB per scenario on
# disk) caches in WORK_DIR (default /tmp/lanegcn-data-scale), then on each:
#   * a whole epoch of `bench --data cache:C --batch-size 32` with 2 workers, cold (the page
#     cache dropped first; needs root, else it says so and the run is warm) and warm: scenarios
#     per second of wall time and per CPU second, and the peak resident set;
#   * `train --max-steps STEPS` (default 40) of a small model (a CPU step is quick; the data
#     side is the paper's: 6 scales, full lane graphs) at batch size 32, with its peak resident
#     set.
# Each run's peak resident set (VmHWM) and largest RssFile (file-backed resident memory),
# RssAnon and AnonHugePages (the part of RssAnon in 2 MiB transparent huge pages, from
# /proc/PID/smaps_rollup), sampled every half second, are printed after it.
# Every figure line carries the load average. Remove WORK_DIR afterwards.
set -euo pipefail
work=${1:-/tmp/lanegcn-data-scale}
large=${2:-200000}
steps=${3:-40}
bin=${LANEGCN:-target/release/lanegcn}
mkdir -p "$work"
cat > "$work/small.toml" <<'TOML'
[model]
channels = 32
actor_widths = [16, 32, 32]
num_lane_blocks = 1
num_att_blocks = 1
TOML
load() { uptime | sed 's/.*load average/load average/'; }
echo "machine: $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores; $(date -u)"
for n in 1000 "$large"; do
  c="$work/cache$n"
  if [ ! -f "$c/manifest.json" ]; then
    nice -n 10 "$bin" preprocess --data "synthetic:$n" --out "$c" --replace 2>&1 | tail -1
  fi
  echo "cache$n: $(du -sb "$c" | cut -f1) bytes, $(($(du -sb "$c" | cut -f1) / n)) per scenario"
done
# Runs a command, sampling its /proc/PID/status; prints its output's last lines, then the
# largest VmHWM, RssFile and RssAnon seen.
sampled() {
  local out="$work/sampled.log" f=0 a=0 h=0 t=0
  "$@" > "$out" 2>&1 &
  local pid=$!
  while kill -0 "$pid" 2>/dev/null; do
    if [ -r "/proc/$pid/status" ]; then
      local rf ra rh rt
      rf=$(awk '/^RssFile:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
      ra=$(awk '/^RssAnon:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
      rh=$(awk '/^VmHWM:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
      rt=$(awk '/^AnonHugePages:/ {print $2}' "/proc/$pid/smaps_rollup" 2>/dev/null || echo 0)
      [ "${rf:-0}" -gt "$f" ] && f=$rf
      [ "${ra:-0}" -gt "$a" ] && a=$ra
      [ "${rh:-0}" -gt "$h" ] && h=$rh
      [ "${rt:-0}" -gt "$t" ] && t=$rt
    fi
    sleep 0.5
  done
  wait "$pid"
  grep -v "^\s*epoch" "$out" | tail -3
  echo "peak resident set (VmHWM, sampled) ${h} KiB, largest RssFile ${f} KiB, largest RssAnon ${a} KiB (AnonHugePages ${t} KiB)"
}
drop() {
  sync
  if [ "$(id -u)" = 0 ] && echo 3 > /proc/sys/vm/drop_caches 2>/dev/null; then
    echo "(page cache dropped)"
  else
    echo "(could not drop the page cache: not root; this run is warm)"
  fi
}
for n in 1000 "$large"; do
  c="$work/cache$n"
  for mode in cold warm; do
    echo "== whole epoch, $mode: bench --data cache:$c --batch-size 32 --data-workers 2"
    [ "$mode" = cold ] && drop
    echo "before: $(load)"
    sampled nice -n 10 "$bin" bench --data "cache:$c" --batch-size 32 --data-workers 2
    echo "after: $(load)"
  done
  echo "== train --max-steps $steps on cache:$c"
  echo "before: $(load)"
  rm -rf "$work/run$n"
  sampled nice -n 10 "$bin" train --device cpu --data "cache:$c" --config "$work/small.toml" \
    --batch-size 32 --max-steps "$steps" --log-every 20 --out "$work/run$n"
  echo "after: $(load)"
done
