#!/usr/bin/env bash
# GRPO ablations from one BC checkpoint: each variant is a `pidrive train grpo` run with one
# setting changed from the defaults, evaluated on the test split beside BC (same seed, same
# per-clip noise). Writes OUT/ablations.md (the table) and keeps every run and report.
#
#   scripts/grpo-ablations.sh BC_RUN DATA OUT [variant …]
#
# PIDRIVE=path/to/binary pins the binary (default target/release/pidrive).
# Variants (default: all): base k4 k1 clip005 beta0 beta05 g4 sde noref epochs1 seed1
set -euo pipefail
BC=${1:?BC run or checkpoint}; DATA=${2:?data set}; OUT=${3:?output dir}; shift 3
BIN=${PIDRIVE:-target/release/pidrive}
declare -A SETS=(
  [base]=""
  [k4]="--set flow_draws=4"
  [k1]="--set flow_draws=1"
  [clip005]="--set clip_eps=0.05"
  [beta0]="--set kl_beta=0.0"
  [beta05]="--set kl_beta=0.5"
  [g4]="--set group_size=4"
  [sde]="--set exploration=\"sde\""
  [noref]="--set w_ref=0.0"
  [epochs1]="--set epochs=1"
  [seed1]="--set seed=1"
)
VARIANTS=("$@"); [ ${#VARIANTS[@]} -gt 0 ] || VARIANTS=(base k4 k1 clip005 beta0 beta05 g4 sde noref epochs1 seed1)
mkdir -p "$OUT"
for v in "${VARIANTS[@]}"; do
  run="$OUT/$v"
  if [ ! -f "$run/eval/report.json" ]; then
    start=$(date +%s)
    # shellcheck disable=SC2086
    # The base settings are spelled out so a change of the defaults cannot change an ablation.
    eval "$BIN" train grpo --init "$BC" --data "$DATA" --out "$run" --set eval_scenes=200 --set eval_every=20 \
      --set steps=60 --set lr=3e-4 --set flow_draws=2 --set epochs=2 --set group_size=8 --set kl_beta=0.05 \
      --set clip_eps=0.2 ${SETS[$v]} \
      > "$run.log" 2>&1
    echo $(( $(date +%s) - start )) > "$run/wall_s"
    echo "${SETS[$v]:-defaults}" | sed 's/--set //g' > "$run/setting"
    "$BIN" eval --data "$DATA" --split test --model bc="$BC" --model grpo="$run" --out "$run/eval" >> "$run.log" 2>&1
  fi
done
python3 - "$OUT" "${VARIANTS[@]}" <<'PY'
import json, sys
out, variants = sys.argv[1], sys.argv[2:]
rows = ["| variant | setting | GRPO wall (s) | m.ADE BC → GRPO | Δ ADE | m.FDE | jerk RMS ratio (mean / median) | turn acc. | collisions | reward |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
for v in variants:
    r = json.load(open(f"{out}/{v}/eval/report.json"))["models"]
    b, g = r["bc"], r["grpo"]
    wall = open(f"{out}/{v}/wall_s").read().strip()
    setting = open(f"{out}/{v}/setting").read().strip()
    rows.append(f"| {v} | `{setting}` | {wall} | {b['ade_mean']:.2f} → {g['ade_mean']:.2f} | {100*(g['ade_mean']/b['ade_mean']-1):+.1f}% | "
                f"{b['fde_mean']:.2f} → {g['fde_mean']:.2f} | {b['jerk_rms_ratio_mean']:.2f}/{b['jerk_rms_ratio_median']:.2f} → "
                f"{g['jerk_rms_ratio_mean']:.2f}/{g['jerk_rms_ratio_median']:.2f} | {100*b['turn_command_accuracy']:.0f}% → {100*g['turn_command_accuracy']:.0f}% | "
                f"{100*b['collision_rate']:.1f}% → {100*g['collision_rate']:.1f}% | {b['reward']:.3f} → {g['reward']:.3f} |")
open(f"{out}/ablations.md", "w").write("\n".join(rows) + "\n")
print("\n".join(rows))
PY
