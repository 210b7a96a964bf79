#!/usr/bin/env bash
# The fuzz targets of tests/fuzz.rs, long: every target gets
# FORCING_FUZZ_INPUTS mutated inputs (default 100000) from a fresh seed,
# one target at a time, and one line each of inputs, errors (refused
# inputs), crashes, peak memory per input and time.
#
#   bash benches/fuzz.sh [TARGET ...]     # default: all targets
#
# Environment: FORCING_FUZZ_INPUTS, FORCING_FUZZ_SEED (replays a printed
# seed), FORCING_FUZZ_TIMEOUT_S (per-input limit, default 10). A failing
# input is saved under target/tmp/fuzz-crashes/ and its path printed; once
# fixed, copy it to tests/fixtures/fuzz/crashes/ (named TARGET-...), where
# every run replays it. Results are in docs/fuzz.md.
set -uo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
export FORCING_FUZZ_INPUTS=${FORCING_FUZZ_INPUTS:-100000}
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  targets=(mcap cdr image dataset_toml config_json denoiser fdp tokenizer image_tokenizer train_state tensors serve_frame labels)
fi
cargo test --release --test fuzz --no-run || exit 1
status=0
echo "# $(date -u +%F) $(lscpu | sed -n 's/^Model name: *//p' | head -1), $(nproc) cores, FORCING_FUZZ_INPUTS=$FORCING_FUZZ_INPUTS"
for t in "${targets[@]}"; do
  # --exact: one target per process, so one abort cannot hide the others.
  log=$(cargo test --release --test fuzz -- --exact "fuzz_$t" --nocapture 2>&1)
  rc=$?
  line=$(grep "^fuzz $t: .* inputs," <<<"$log" | tail -1)
  if [ $rc -ne 0 ]; then
    status=1
    echo "$t: FAILED (exit $rc)"
    grep -E "^fuzz |panicked|memory allocation|saved to" <<<"$log" | head -20
  else
    echo "$line"
  fi
done
exit $status
