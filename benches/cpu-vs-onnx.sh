#!/usr/bin/env bash
# forcing, PyTorch eager and ONNX Runtime on this CPU, side by side in one
# run (benches/cpu_vs_onnx.py; docs/perf.md has its table). Makes a virtual
# environment with the forcing package, the PyTorch twin, onnx and
# onnxruntime (about 6 GB with torch's CUDA libraries) at
# $FORCING_BENCH_VENV (default target/bench-venv), reused by later runs.
#   bash benches/cpu-vs-onnx.sh [--models small,base] [--batches 1,60] [--rounds 9]
# With --train first, the same venv times training instead
# (benches/train_vs_torch.py: forcing's trainer against PyTorch eager AdamW):
#   bash benches/cpu-vs-onnx.sh --train [--rounds 5]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${FORCING_BENCH_VENV:-$PWD/target/bench-venv}
cargo build --release -q
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
# The engine's build shares target/, so the package is this checkout's.
CARGO_TARGET_DIR="$PWD/target" "$VENV/bin/pip" install -q ./python './python/torch[test]'
if [ "${1:-}" = "--train" ]; then
  shift
  # The bench binary's path carries a hash: cargo names it in its JSON.
  BIN=$(cargo bench --bench train --no-run --message-format=json -q \
    | "$VENV/bin/python" -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "train" and m.get("executable"):
        print(m["executable"])')
  exec "$VENV/bin/python" benches/train_vs_torch.py --bench-bin "$BIN" "$@"
fi
exec "$VENV/bin/python" benches/cpu_vs_onnx.py --forcing-bin target/release/forcing "$@"
