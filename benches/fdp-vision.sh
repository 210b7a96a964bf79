#!/usr/bin/env bash
# FDP's vision setting (`pcd > vision`) on the insertion task's RGB camera:
# a jointly conditioned MDF policy on the point cloud and RGB frames, an FDP
# base on the cloud alone (`--hide rgb`) and the FDP (a residual over all),
# each trained the same way on the same demonstrations, evaluated closed loop
# by default and under the three image-only shifts. Prints a markdown table
# (docs/fdp.md, "Vision").
#
#   bash benches/fdp-vision.sh OUT_DIR
#
# Environment: DEMOS (expert episodes, default 200), SIZE (frame side,
# default 24), STEPS (optimiser steps per model, default 2000), EPISODES
# (closed-loop episodes per cell, default 50), EVAL_SEED (default 555123, a
# seed never used for a choice).
set -euo pipefail
out=$1
mkdir -p "$out"
out=$(realpath "$out")
demos=${DEMOS:-200}
size=${SIZE:-24}
steps=${STEPS:-2000}
episodes=${EPISODES:-50}
eval_seed=${EVAL_SEED:-555123}
root=$(cd "$(dirname "$0")/.." && pwd)
F=$root/target/release/forcing
tok=$root/assets/demo/tokenizer.safetensors
cfg=$root/assets/demo/denoiser.json
[ -x "$F" ] || (cd "$root" && cargo build --release)

"$F" task generate --episodes "$demos" --seed 1 --rgb "${size}x${size}" --output "$out/demos" 2>/dev/null
cat > "$out/pcd_vision.toml" <<TOML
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
common=(--dataset "$out/pcd_vision.toml" --tokenizer "$tok" --steps "$steps" --batch 64 --window 10 --seed 1)
"$F" train --config "$cfg" --output "$out/joint.safetensors" "${common[@]}" 2>/dev/null
"$F" train --config "$cfg" --output "$out/base.safetensors" --hide rgb "${common[@]}" 2>/dev/null
"$F" train-residual --base "$out/base.safetensors" --hide rgb --output "$out/fdp.safetensors" "${common[@]}" 2>/dev/null

rate() {
  "$F" task eval --checkpoint "$1" --tokenizer "$tok" --episodes "$episodes" --seed "$eval_seed" \
    --device cpu --max-steps 300 --json "${@:2}" 2>/dev/null |
    python3 -c 'import json, sys; print("%.0f%%" % (100 * json.load(sys.stdin)["success_rate"]))'
}
echo "| policy | default | \`--rgb-color 1\` | \`--rgb-distractors 6\` | \`--rgb-occlusion 0.2\` |"
echo "| --- | --- | --- | --- | --- |"
for m in joint fdp base; do
  row="| $m"
  for shift in "" "--rgb-color 1" "--rgb-distractors 6" "--rgb-occlusion 0.2"; do
    # shellcheck disable=SC2086
    row="$row | $(rate "$out/$m.safetensors" $shift)"
  done
  echo "$row |"
done
