#!/usr/bin/env bash
# forcing, PyTorch eager and ONNX Runtime on this CPU, side by side in one
# run (benches/cpu_vs_onnx.py; docs/perf.md has its table). Makes a virtual
# environment with the forcing package, the PyTorch twin, onnx and
# onnxruntime (about 6 GB with torch's CUDA libraries) at
# $FORCING_BENCH_VENV (default target/bench-venv), reused by later runs.
#   bash benches/cpu-vs-onnx.sh [--models small,base] [--batches 1,60] [--rounds 9]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${FORCING_BENCH_VENV:-$PWD/target/bench-venv}
cargo build --release -q
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
# The engine's build shares target/, so the package is this checkout's.
CARGO_TARGET_DIR="$PWD/target" "$VENV/bin/pip" install -q ./python './python/torch[test]'
exec "$VENV/bin/python" benches/cpu_vs_onnx.py --forcing-bin target/release/forcing "$@"
