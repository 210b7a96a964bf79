#!/usr/bin/env bash
# FDP's vision setting (`pcd > vision`) on the insertion task's RGB camera:
# per demonstration count, an image tokenizer trained on those demos'
# frames, a jointly conditioned MDF policy on the point cloud and the frame
# latents, an FDP base on the cloud alone (`--hide rgb`) and the FDP (a
# residual over all), each trained the same way on the same demonstrations,
# evaluated closed loop by default and under the three image-only shifts.
# Prints a markdown table (docs/fdp.md, "Vision").
#
#   bash benches/fdp-vision.sh OUT_DIR
#
# Environment: DEMOS (demonstration counts, default "10 50 100"), SIZE
# (frame side, default 24), STEPS (optimiser steps per model and for the
# image tokenizer, default 2000), EPISODES (closed-loop episodes per cell,
# default 100: ±5 points), EVAL_SEED (default 909091, a seed never used for
# a choice), FORCING (the binary, default target/release/forcing).
set -euo pipefail
out=$1
mkdir -p "$out"
out=$(realpath "$out")
demos=${DEMOS:-10 50 100}
size=${SIZE:-24}
steps=${STEPS:-2000}
episodes=${EPISODES:-100}
eval_seed=${EVAL_SEED:-909091}
root=$(cd "$(dirname "$0")/.." && pwd)
F=${FORCING:-$root/target/release/forcing}
tok=$root/assets/demo/tokenizer.safetensors
cfg=$root/assets/demo/denoiser.json
[ -x "$F" ] || (cd "$root" && cargo build --release)

most=$(printf '%s\n' $demos | sort -n | tail -1)
# Episode i of a seed is the same whatever the count, so the first n of one
# run are the n-demonstration set.
"$F" task generate --episodes "$most" --seed 1 --rgb "${size}x${size}" --output "$out/all" 2>/dev/null

rate() {
  "$F" task eval --checkpoint "$1" --tokenizer "$tok" --tokenizer "$2" --episodes "$episodes" \
    --seed "$eval_seed" --device cpu --max-steps 300 --json "${@:3}" 2>/dev/null |
    python3 -c 'import json, sys; print("%.0f%%" % (100 * json.load(sys.stdin)["success_rate"]))'
}
echo "| demos | policy | default | \`--rgb-color 1\` | \`--rgb-distractors 6\` | \`--rgb-occlusion 0.2\` |"
echo "| --- | --- | --- | --- | --- | --- |"
for n in $demos; do
  d=$out/$n
  mkdir -p "$d/demos"
  for i in $(seq 0 $((n - 1))); do
    cp "$out/all/$(printf 'episode_%04d.mcap' "$i")" "$d/demos/"
  done
  cat > "$d/pcd_vision.toml" <<TOML
rate_hz = 10.0
episodes = ["demos/episode_*.mcap"]

[[modality]]
name = "pc_partial"
role = "observation"
topic = "/camera/points"
points = 128
relative_to = "proprio"

[[modality]]
name = "rgb"
role = "observation"
topic = "/camera/color/image_raw"
width = $size
height = $size

[[modality]]
name = "wrench"
role = "observation"
topic = "/ft_sensor/wrench"

[[modality]]
name = "proprio"
role = "observation"
topic = "/ee_pose"

[[modality]]
name = "action"
role = "action"
topic = "/action"

[[modality]]
name = "reward"
role = "reward"
topic = "/reward"
TOML
  img=$d/image_tokenizer.safetensors
  "$F" tokenizer train --dataset "$d/pcd_vision.toml" --modality rgb --output "$img" \
    --steps "$steps" --batch 64 --lr 1e-3 --lr-end 1e-4 --seed 1 --grid "$d/reconstructions.png" 2>/dev/null
  common=(--dataset "$d/pcd_vision.toml" --tokenizer "$tok" --tokenizer "$img" --steps "$steps" --batch 64 --window 10 --seed 1)
  "$F" train --config "$cfg" --output "$d/joint.safetensors" "${common[@]}" 2>/dev/null
  "$F" train --config "$cfg" --output "$d/base.safetensors" --hide rgb "${common[@]}" 2>/dev/null
  "$F" train-residual --base "$d/base.safetensors" --hide rgb --output "$d/fdp.safetensors" "${common[@]}" 2>/dev/null
  for m in joint fdp base; do
    row="| $n | $m"
    for shift in "" "--rgb-color 1" "--rgb-distractors 6" "--rgb-occlusion 0.2"; do
      # shellcheck disable=SC2086
      row="$row | $(rate "$d/$m.safetensors" "$img" $shift)"
      # The base never reads the frame: one run stands for every shift.
      [ "$m" = base ] && { row="$row | (same) | (same) | (same)"; break; }
    done
    echo "$row |"
  done
done
