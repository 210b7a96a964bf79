#!/usr/bin/env bash
# The ablations of "Multimodal Representation Learning for Multisensory Video
# Simulation" for the multisensory fusion front-end on the insertion
# task (docs/fusion.md, "Ablations"): trains the variants, rolls each out with
# `forcing simulate` and prints markdown tables of the latent MSE and Chamfer
# distance over the future steps.
#
#   benches/fusion-ablations.sh TRAIN_DIR HELD_DIR TOKENIZER OUT_DIR
#
# TRAIN_DIR and HELD_DIR are `forcing task generate` folders (their
# dataset_senses.toml is used; nothing is written into them). Variants:
#   main      fused, 4 senses, softmax + relaxed (Tables 1b, 6 and 1d), seeds $SEEDS
#   mean, max, concat        fuse ablations (relaxed), seeds $SEEDS
#   none, hard               interaction ablations (softmax), seeds $SEEDS
#   plain     plain MDF, the senses fed raw, seeds $SEEDS
#   blind     plain MDF on a dataset without the senses (the control: what
#             the clouds and actions alone give), seeds $SEEDS
#   only_X    fused, `senses` = [X], the other senses left out of the
#             dataset (one model per sense), seeds $SINGLE_SEEDS
# Every 4-sense model is evaluated with all senses and with each one dropped
# (`simulate --drop-sense X`; the fuse/interaction ablations on the first of
# $SEEDS only); main and plain also with no sense, main with each sense
# alone. Every 4-sense model (and plain) runs again with all senses under the
# simulate seeds in $EXTRA_SIM_SEEDS: the sampling noise, which Table 1d
# averages over with the training seeds.
#
# Environment (defaults = the measured setup of docs/fusion.md): STEPS=1500
# BATCH=32 WINDOW=8 SEEDS="1 2" SINGLE_SEEDS="1" SIM_WINDOWS=12 SIM_STEPS=20
# SIM_SEED=0 EXTRA_SIM_SEEDS="1 2" NICE=19 FORCING=target/release/forcing.
# IMAGE_TOKENIZER=IMG (a `patch-ae/1` file; the folders recorded with
# `task generate --rgb`): every view also holds the `rgb` camera modality of
# the folders' dataset_rgb.toml, the models read it through IMG, and
# `simulate --modality rgb` predicts the future frames, scored by frame MSE,
# PSNR and SSIM (METRICS, `key:label:digits` of simulate's JSON, comma-separated;
# default latent MSE and Chamfer, or those three with IMAGE_TOKENIZER).
# Checkpoints and simulate outputs already in OUT_DIR are reused, so an
# interrupted run continues where it stopped. Everything runs sequentially
# under `nice -n $NICE`; wall times go to OUT_DIR/times.tsv, the tables to
# stdout and OUT_DIR/tables.md. Needs python3 (3.11+, for tomllib).
set -euo pipefail

die() {
    echo "fusion-ablations: $*" >&2
    exit 1
}
[ $# -eq 4 ] || die "usage: $0 TRAIN_DIR HELD_DIR TOKENIZER OUT_DIR"
root=$(cd "$(dirname "$0")/.." && pwd)
TRAIN=$(cd "$1" 2>/dev/null && pwd) || die "no folder $1"
HELD=$(cd "$2" 2>/dev/null && pwd) || die "no folder $2"
[ -f "$3" ] || die "no tokenizer file $3"
TOK=$(cd "$(dirname "$3")" && pwd)/$(basename "$3")
mkdir -p "$4"
OUT=$(cd "$4" && pwd)
for d in "$TRAIN" "$HELD"; do
    [ -f "$d/dataset_senses.toml" ] || die "$d has no dataset_senses.toml (make it with forcing task generate)"
done
STEPS=${STEPS:-1500}
BATCH=${BATCH:-32}
WINDOW=${WINDOW:-8}
SEEDS=${SEEDS:-1 2}
SINGLE_SEEDS=${SINGLE_SEEDS:-1}
SIM_WINDOWS=${SIM_WINDOWS:-12}
SIM_STEPS=${SIM_STEPS:-20}
SIM_SEED=${SIM_SEED:-0}
EXTRA_SIM_SEEDS=${EXTRA_SIM_SEEDS:-1 2}
NICE=${NICE:-19}
FORCING=${FORCING:-$root/target/release/forcing}
[ -x "$FORCING" ] || die "no forcing binary at $FORCING (cargo build --release)"
command -v python3 >/dev/null || die "python3 is needed for the tables"
SENSES=(wrench proprio gripper commanded)
IMG=${IMAGE_TOKENIZER:-}
tok_args=(--tokenizer "$TOK")
sim_args=()
if [ -n "$IMG" ]; then
    [ -f "$IMG" ] || die "no image tokenizer file $IMG"
    IMG=$(cd "$(dirname "$IMG")" && pwd)/$(basename "$IMG")
    tok_args+=(--tokenizer "$IMG")
    sim_args=(--modality rgb)
    for d in "$TRAIN" "$HELD"; do
        [ -f "$d/dataset_rgb.toml" ] || die "$d has no dataset_rgb.toml (make it with forcing task generate --rgb)"
    done
    METRICS=${METRICS:-mse:frame MSE:5,psnr_db:PSNR (dB):2,ssim:SSIM:3}
else
    METRICS=${METRICS:-latent_mse:latent MSE:4,chamfer:Chamfer:5}
fi
mkdir -p "$OUT/configs" "$OUT/data" "$OUT/models" "$OUT/eval"

# Configs: the small config of docs/fusion.md's measured section.
backbone='"d_model": 128, "n_layers": 4, "n_heads": 4, "mlp_ratio": 4, "level_embed_dim": 32, "max_len": 16, "levels": 1000, "prediction": "v_prediction"'
fused_config() { # NAME SENSES_JSON FUSE INTERACTION
    cat >"$OUT/configs/$1.json" <<EOF
{$backbone,
 "fusion": {"senses": $2, "anchor": "pc_partial", "hidden": 64, "latent": 32, "dim": 32, "fuse": "$3", "interaction": "$4"}}
EOF
}
all='["wrench", "proprio", "gripper", "commanded"]'
fused_config main "$all" softmax relaxed
fused_config mean "$all" mean relaxed
fused_config max "$all" max relaxed
fused_config concat "$all" concat relaxed
fused_config none "$all" softmax none
fused_config hard "$all" softmax hard
echo "{$backbone}" >"$OUT/configs/plain.json"
echo "{$backbone}" >"$OUT/configs/blind.json"
for s in "${SENSES[@]}"; do
    fused_config "only_$s" "[\"$s\"]" softmax relaxed
done

# Datasets: the senses view, and per sense a view without the other senses
# (absolute episode globs, written under OUT/data).
python3 - "$TRAIN" "$HELD" "$OUT/data" "$IMG" "${SENSES[@]}" <<'EOF'
import json, os, re, sys, tomllib
train, held, out, img, senses = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5:]
for tag, d in (("train", train), ("held", held)):
    src = os.path.join(d, "dataset_senses.toml")
    text = open(src).read()
    if img:
        # The camera block of dataset_rgb.toml, appended to every view.
        rgb = open(os.path.join(d, "dataset_rgb.toml")).read()
        blocks = re.split(r"(?m)^\[\[modality\]\]\s*$", rgb)[1:]
        cam = [b for b in blocks if tomllib.loads("[[modality]]" + b)["modality"][0]["name"] == "rgb"]
        if not cam:
            sys.exit(f"fusion-ablations: {d}/dataset_rgb.toml has no rgb modality")
        text = text.rstrip() + "\n\n[[modality]]" + cam[0]
    spec = tomllib.loads(text)
    names = [m["name"] for m in spec.get("modality", [])]
    missing = [s for s in senses if s not in names]
    if missing:
        sys.exit(f"fusion-ablations: {src} has no modality {', '.join(missing)}")
    globs = json.dumps([os.path.join(d, p) for p in spec["episodes"]])
    head, *blocks = re.split(r"(?m)^\[\[modality\]\]\s*$", text)
    head = re.sub(r"(?m)^episodes\s*=.*$", lambda _: f"episodes = {globs}", head)
    # A cloud loaded relative_to a sense keeps that sense in the data as
    # privileged (the origin of its points, never fed at run time, where
    # `simulate` discards it), so a view without it still reads the clouds.
    origins = {m["relative_to"] for m in spec["modality"] if "relative_to" in m}
    def view(keep):
        kept = []
        for b, n in zip(blocks, names):
            if n not in senses or n in keep:
                kept.append(b)
            elif n in origins:
                kept.append(re.sub(r'(?m)^role\s*=\s*"observation"', 'role = "privileged"', b))
        return head + "".join("[[modality]]" + b for b in kept)
    open(os.path.join(out, f"{tag}_all.toml"), "w").write(view(senses))
    for s in senses:
        open(os.path.join(out, f"{tag}_only_{s}.toml"), "w").write(view([s]))
    open(os.path.join(out, f"{tag}_none.toml"), "w").write(view([]))
EOF

times="$OUT/times.tsv"
[ -f "$times" ] || printf 'what\tseconds\n' >"$times"
manifest="$OUT/manifest.tsv"
: >"$manifest"

train() { # NAME SEED DATA_TAG
    local ck="$OUT/models/$1_s$2/m.safetensors"
    if [ ! -f "$ck" ]; then
        mkdir -p "$(dirname "$ck")"
        echo "fusion-ablations: training $1 (seed $2)" >&2
        local t0=$SECONDS
        nice -n "$NICE" "$FORCING" train --dataset "$OUT/data/train_$3.toml" \
            --config "$OUT/configs/$1.json" "${tok_args[@]}" --output "$ck" \
            --steps "$STEPS" --batch "$BATCH" --window "$WINDOW" --seed "$2" \
            >"$OUT/models/$1_s$2/train.log" 2>&1 ||
            die "training $1 seed $2 failed: $(tail -n 1 "$OUT/models/$1_s$2/train.log")"
        printf 'train %s s%s\t%s\n' "$1" "$2" $((SECONDS - t0)) >>"$times"
    fi
}

evaluate() { # NAME SEED DATA_TAG EVAL DROP [SIM_SEED]
    local sim_seed=${6:-$SIM_SEED}
    local f="$OUT/eval/$1_s$2__$4__sim$sim_seed.json"
    if [ ! -f "$f" ]; then
        local drop=()
        [ -z "$5" ] || drop=(--drop-sense "$5")
        local t0=$SECONDS
        nice -n "$NICE" "$FORCING" simulate --checkpoint "$OUT/models/$1_s$2/m.safetensors" \
            "${tok_args[@]}" "${sim_args[@]}" --dataset "$OUT/data/held_$3.toml" --windows "$SIM_WINDOWS" \
            --steps "$SIM_STEPS" --seed "$sim_seed" "${drop[@]}" --json \
            >"$f.tmp" 2>"$OUT/eval/last.err" ||
            die "simulate $1 seed $2 ($4) failed: $(tail -n 1 "$OUT/eval/last.err")"
        mv "$f.tmp" "$f"
        printf 'simulate %s s%s %s sim%s\t%s\n' "$1" "$2" "$4" "$sim_seed" $((SECONDS - t0)) >>"$times"
    fi
    printf '%s\t%s\t%s\t%s\t%s\n' "$1" "$2" "$4" "$sim_seed" "$f" >>"$manifest"
}

others() { # the senses other than $1, comma-separated
    local o=()
    for s in "${SENSES[@]}"; do [ "$s" = "$1" ] || o+=("$s"); done
    (IFS=,; echo "${o[*]}")
}
all_csv=$(IFS=,; echo "${SENSES[*]}")

first_seed=${SEEDS%% *}
for v in main mean max concat none hard plain; do
    for seed in $SEEDS; do
        train "$v" "$seed" all
        evaluate "$v" "$seed" all all ""
        # The fusion ablations are rolled out without a sense on the first
        # seed only (to keep the run short); main and plain on every seed.
        if [ "$v" = main ] || [ "$v" = plain ] || [ "$seed" = "$first_seed" ]; then
            for s in "${SENSES[@]}"; do
                evaluate "$v" "$seed" all "no_$s" "$s"
            done
        fi
        if [ "$v" = main ]; then
            for s in "${SENSES[@]}"; do
                evaluate "$v" "$seed" all "alone_$s" "$(others "$s")"
            done
        fi
        if [ "$v" = main ] || [ "$v" = plain ]; then
            evaluate "$v" "$seed" all nothing "$all_csv"
        fi
        for e in $EXTRA_SIM_SEEDS; do
            evaluate "$v" "$seed" all all "" "$e"
        done
    done
done
for seed in $SEEDS; do
    train blind "$seed" none
    for e in $SIM_SEED $EXTRA_SIM_SEEDS; do
        evaluate blind "$seed" none all "" "$e"
    done
done
for s in "${SENSES[@]}"; do
    for seed in $SINGLE_SEEDS; do
        train "only_$s" "$seed" "only_$s"
        evaluate "only_$s" "$seed" "only_$s" all ""
    done
done

python3 - "$manifest" "$SIM_SEED" "$METRICS" "${SENSES[@]}" <<'EOF' | tee "$OUT/tables.md"
import json, sys
from collections import defaultdict
manifest, sim_seed, metrics, senses = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
# (key in simulate's JSON, column label, digits)
KEYS = [(k, l, int(d)) for k, l, d in (m.split(":") for m in metrics.split(","))]
LABELS = [l for _, l, _ in KEYS]

def heads(prefix):
    return [f"{prefix}: {LABELS[0]}"] + LABELS[1:]
runs = defaultdict(dict)  # (model, eval, sim seed) -> {train seed: per-step rows}
for line in open(manifest):
    model, seed, ev, sseed, path = line.rstrip("\n").split("\t")
    runs[(model, ev, sseed)][seed] = json.load(open(path))["future"]

def mean(v):
    return sum(v) / len(v)

def summary(model, ev, key, sseed=sim_seed, only=None):
    """Mean over the future steps, then over training seeds (those in `only`
    when given); the per-seed values."""
    r = runs.get((model, ev, sseed))
    if not r:
        return None
    ks = [k for k in sorted(r, key=int) if only is None or k in only]
    if not ks:
        return None
    per = [mean([s[key] for s in r[k]]) for k in ks]
    return mean(per), per

def cell(model, ev, key, digits):
    s = summary(model, ev, key)
    if s is None:
        return "–"
    m, per = s
    if len(per) == 1:
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} ({', '.join(f'{p:.{digits}f}' for p in per)})"

def cells(model, ev):
    return [cell(model, ev, k, d) for k, _, d in KEYS]

def seeds(model, ev="all"):
    r = runs.get((model, ev, sim_seed), {})
    return ", ".join(sorted(r, key=int)) or "–"

def table(header, rows):
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print()

print("Means over the future steps; with several training seeds, their mean and (per seed).\n")
print("**Table 1b (and the paper's Table 6): senses missing at test time** "
      "(`simulate --drop-sense`); the models are trained with all 4 senses.\n")
rows = [["all 4 senses"] + cells("main", "all") + cells("plain", "all")]
rows += [[f"no {s}"] + cells("main", f"no_{s}") + cells("plain", f"no_{s}") for s in senses]
rows += [[f"{s} alone"] + cells("main", f"alone_{s}") + cells("plain", f"alone_{s}") for s in senses]
rows += [["no sense"] + cells("main", "nothing") + cells("plain", "nothing")]
table(["test-time senses"] + heads("fused (softmax, relaxed)")
      + heads("plain MDF, senses raw"), rows)

print("**One-sense models** (trained with `senses` = [that one], the other senses "
      "not in the dataset) vs the 4-sense model given that sense alone.\n")
rows = [[s, seeds(f"only_{s}")] + cells(f"only_{s}", "all") + cells("main", f"alone_{s}")
        for s in senses]
rows.append(["all 4 (main)", seeds("main")] + cells("main", "all") + [""] * len(KEYS))
table(["sense", "seeds"] + heads("trained on it alone")
      + heads("4-sense model, it alone at test"), rows)

print("**Table 1d: fusion and interaction.** The middle columns pool every simulate seed "
      "(sampling noise) with the training seeds; the last columns are the means over the 4 "
      "one-sense-missing evaluations (robustness, simulate seed "
      f"{sim_seed}), with their change from all senses present on the same training seeds "
      "(listed).\n")
variants = [("max", "max, relaxed"), ("mean", "mean, relaxed"), ("concat", "concat, relaxed"),
            ("main", "**softmax, relaxed** (full)"), ("none", "softmax, none (no y')"),
            ("hard", "softmax, hard projection"), ("plain", "plain MDF, senses raw"),
            ("blind", "plain MDF, no senses in the data")]
def missing_mean(model, key, digits):
    have = [set(runs.get((model, f"no_{s}", sim_seed), {})) for s in senses]
    common = set.intersection(*have)
    if not common:
        return "–"
    miss = mean([summary(model, f"no_{s}", key, only=common)[0] for s in senses])
    full = summary(model, "all", key, only=common)[0]
    return f"{miss:.{digits}f} ({100 * (miss / full - 1):+.1f}%)"
def missing_seeds(model):
    have = [set(runs.get((model, f"no_{s}", sim_seed), {})) for s in senses]
    return ", ".join(sorted(set.intersection(*have), key=int)) or "–"
def spread(model, key, digits):
    """Mean ± sample sd over every (training seed, simulate seed) run."""
    v = [mean([s[key] for s in steps]) for (m, ev, _), r in runs.items()
         if m == model and ev == "all" for steps in r.values()]
    if len(v) < 2:
        return "–"
    mu = mean(v)
    sd = (sum((x - mu) ** 2 for x in v) / (len(v) - 1)) ** 0.5
    return f"{mu:.{digits}f} ± {sd:.{digits}f} ({len(v)})"
rows = [[name, seeds(m)] + cells(m, "all")
        + [spread(m, k, d) for k, _, d in KEYS]
        + [missing_seeds(m)] + [missing_mean(m, k, d) for k, _, d in KEYS]
        for m, name in variants]
table(["variant", "training seeds", f"{LABELS[0]} (simulate seed {sim_seed})"] + LABELS[1:]
      + [f"{LABELS[0]}, mean ± sd over training × simulate seeds (runs)"] + LABELS[1:]
      + ["seeds"] + heads("one sense missing"), rows)

extra = sorted({k[2] for k in runs if k[0] == "main" and k[2] != sim_seed}, key=int)
if extra:
    print(f"**Training seed vs sampling noise**: {' / '.join(LABELS)} of every all-senses run.\n")
    sims = [sim_seed] + extra
    rows = []
    for m, name in variants:
        tr = sorted({k for ss in sims for k in runs.get((m, "all", ss), {})}, key=int)
        for k in tr:
            row = [name, k]
            for ss in sims:
                st = runs.get((m, "all", ss), {}).get(k)
                row.append("–" if st is None else " / ".join(
                    f"{mean([s[k] for s in st]):.{d}f}" for k, _, d in KEYS))
            rows.append(row)
    table(["variant", "training seed"] + [f"simulate seed {ss}" for ss in sims], rows)

print(f"**Per future step**, all senses present (mean over training seeds): {' / '.join(LABELS)}.\n")
n = max(len(v) for r in runs.values() for v in r.values())
models = [(m, name) for m, name in variants] + [(f"only_{s}", f"only {s}") for s in senses]
rows = []
for m, name in models:
    r = runs.get((m, "all", sim_seed))
    if not r:
        continue
    row = [name]
    for t in range(n):
        row.append(" / ".join(f"{mean([r[s][t][k] for s in r]):.{d}f}" for k, _, d in KEYS))
    rows.append(row)
table(["model"] + [f"step {t + 1}" for t in range(n)], rows)
EOF
awk -F'\t' 'NR > 1 && $1 ~ /^train/ {t += $2} NR > 1 && $1 ~ /^simulate/ {s += $2}
    END {printf "fusion-ablations: wall time logged in this OUT_DIR: training %d s, simulate %d s\n", t, s}' "$times" >&2
