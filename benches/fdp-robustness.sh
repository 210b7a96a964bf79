#!/usr/bin/env bash
# FDP §V-B / Table III on the insertion task: a jointly conditioned MDF policy
# vs an FDP policy (base on proprioception + wrench, residual over all) trained
# on the same 10, 50 and 100 demonstrations, evaluated closed loop in the
# default setting and under point cloud shifts. Prints a markdown table.
#
#   bash benches/fdp-robustness.sh DEMOS_DIR OUT_DIR
#
# DEMOS_DIR: `forcing task generate --episodes 100 --seed 1 --output DEMOS_DIR`
# (at least 100 episodes). Environment: STEPS (optimiser steps per model,
# default 3000), EPISODES (closed-loop episodes per cell, default 30),
# SIZES (default "10 50 100"), MODE_RATE (default 0, the shipped recipe).
set -euo pipefail
demos=$(realpath "$1")
out=$2
mkdir -p "$out"
out=$(realpath "$out")
steps=${STEPS:-3000}
episodes=${EPISODES:-30}
sizes=${SIZES:-10 50 100}
mode_rate=${MODE_RATE:-0}
root=$(cd "$(dirname "$0")/.." && pwd)
F=$root/target/release/forcing
tok=$root/assets/demo/tokenizer.safetensors
cfg=$root/assets/demo/denoiser.json
[ -x "$F" ] || (cd "$root" && cargo build --release)

# Episode files are named episode_0000.mcap, …: the first n by glob.
glob_for() {
  case $1 in
    10) echo 'episode_000[0-9].mcap' ;;
    50) echo 'episode_00[0-4][0-9].mcap' ;;
    100) echo 'episode_00[0-9][0-9].mcap' ;;
    *) echo "unsupported size $1 (10, 50 or 100)" >&2; exit 2 ;;
  esac
}

common=(--config "$cfg" --tokenizer "$tok" --steps "$steps" --batch 64 --window 10 --seed 1 --mode-rate "$mode_rate")
settings=("default:" "distractors:--pc-distractors 32" "occlusion:--pc-occlusion 0.2" "noise:--pc-noise 0.005")

rows=()
for n in $sizes; do
  d=$out/n$n
  mkdir -p "$d"
  sed "s|^episodes = .*|episodes = [\"$demos/$(glob_for "$n")\"]|" "$demos/dataset.toml" > "$d/dataset.toml"
  [ -f "$d/mdf.safetensors" ] || "$F" train --dataset "$d/dataset.toml" --output "$d/mdf.safetensors" "${common[@]}" 2> "$d/mdf.log"
  [ -f "$d/base.safetensors" ] || "$F" train --dataset "$d/dataset.toml" --output "$d/base.safetensors" --hide pc_partial,pc_full "${common[@]}" 2> "$d/base.log"
  [ -f "$d/fdp.safetensors" ] || "$F" train-residual --base "$d/base.safetensors" --hide pc_partial,pc_full \
    --dataset "$d/dataset.toml" --output "$d/fdp.safetensors" --tokenizer "$tok" --steps "$steps" --batch 64 \
    --window 10 --seed 1 --mode-rate "$mode_rate" 2> "$d/fdp.log"
  for model in mdf fdp; do
    row="| $n | $model |"
    for s in "${settings[@]}"; do
      name=${s%%:*}
      flags=${s#*:}
      # shellcheck disable=SC2086
      r=$("$F" task eval --checkpoint "$d/$model.safetensors" --tokenizer "$tok" --episodes "$episodes" \
        --device cpu --json $flags 2>/dev/null)
      echo "$n $model $name $r" >> "$out/results.txt"
      rate=$(echo "$r" | sed 's/.*"success_rate":\([0-9.e-]*\).*/\1/')
      row="$row $(awk -v r="$rate" 'BEGIN{printf "%.0f%%", 100*r}') |"
    done
    rows+=("$row")
  done
done
echo "| demos | policy | default | --pc-distractors 32 | --pc-occlusion 0.2 | --pc-noise 0.005 |"
echo "| --- | --- | --- | --- | --- | --- |"
printf '%s\n' "${rows[@]}"
