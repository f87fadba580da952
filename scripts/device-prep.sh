#!/usr/bin/env bash
# Build what scripts/device-check.sh runs on a GPU machine, so that machine needs no Rust
# toolchain and no network: stripped release binaries (the CLI, the GPU profiling and memory examples,
# the criterion GPU kernel benchmarks) and the commit they were built from, in dist/
# (git-ignored, about 20 MB). Copy the repository (or just scripts/ and dist/) to the GPU
# machine (Linux x86-64 with the same or a newer glibc, and a Vulkan driver) and run
# scripts/device-check.sh there from the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bin lanegcn --example gemm_kernels --example gpu_step_profile \
  --example gpu_memory
mkdir -p dist
strip -o dist/lanegcn target/release/lanegcn
strip -o dist/gemm_kernels target/release/examples/gemm_kernels
strip -o dist/gpu_step_profile target/release/examples/gpu_step_profile
strip -o dist/gpu_memory target/release/examples/gpu_memory
# The criterion GPU kernel benchmarks: cargo prints the executable's path.
bench=$(cargo bench --bench gpu_kernels --no-run --message-format=json 2>/dev/null |
  python3 -c 'import sys, json
for l in sys.stdin:
    try: m = json.loads(l)
    except ValueError: continue
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "gpu_kernels":
        print(m["executable"])' | tail -1)
strip -o dist/gpu_kernels "$bench"
git rev-parse HEAD > dist/COMMIT
ls -la dist
