#!/usr/bin/env bash
# On a machine with a real (hardware) GPU: build, run the GPU tests (they
# fail rather than skip without an adapter), then the GPU-vs-CPU benchmark
# (small and base, B = 1 and 60, one forward and a 200-step policy sample)
# and print its table. A few minutes in all; extra arguments go to the
# bench (e.g. --repeats 1). Record the table, the card and the date in
# docs/perf.md.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== $(date -u +%Y-%m-%d) $(command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version --format=csv,noheader || true)"
cargo build --release --all-targets
FORCING_REQUIRE_GPU=1 cargo test --release --test gpu_shaders --test gpu_kernels --test gpu_engine --test gpu_golden

# `auto` takes hardware adapters only: a machine with just lavapipe would
# spend hours on the base config at ~1 GFLOP/s, so stop here instead.
probe=$(cargo bench --bench gpu -- --device auto --models small --batches 1 --steps 1 --repeats 1)
if ! grep -q '^GPU:' <<<"$probe"; then
    echo "gpu-check: no hardware GPU adapter; the GPU tests passed, the benchmark needs a real GPU" >&2
    exit 1
fi
cargo bench --bench gpu -- --device auto "$@"
