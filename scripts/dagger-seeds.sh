#!/usr/bin/env bash
# DAgger against its BC initialisation across training seeds: for each seed, BC with the demo's
# BC config (only `seed` changed) and DAgger from it with the demo's DAgger config, both driven on
# the demo's test routes (strict score, paired per route) and evaluated open loop on the test
# clips. Seed 0 can reuse the demo's own runs (DEMO/bc, DEMO/dagger, DEMO/drive). Then
# scripts/paired_seeds.py pools the per-route differences over seeds (a two-level bootstrap:
# seeds, then routes within each) and writes the table.
#
#   scripts/dagger-seeds.sh DEMO_DIR OUT_DIR SEED [SEED …]
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${1:?the demo output directory}; OUT=${2:?output directory}; shift 2
SEEDS=("$@")
# PIDRIVE=path runs that binary (e.g. the one the demo ran); otherwise this checkout's, built.
if [ -z "${PIDRIVE:-}" ]; then
  cargo build --release -p pidrive >/dev/null
fi
B="${PIDRIVE:-${CARGO_TARGET_DIR:-target}/release/pidrive}"
mkdir -p "$OUT"
routes=$(python3 -c "import json; print(json.load(open('$DEMO/report.json'))['closed_loop_config']['routes'])")
duration=$(python3 -c "import json; print(json.load(open('$DEMO/report.json'))['closed_loop_config']['duration_s'])")
for s in "${SEEDS[@]}"; do
  d="$OUT/seed$s"
  mkdir -p "$d"
  if [ "$s" = 0 ] && [ -d "$DEMO/dagger" ]; then
    # The demo's own runs, drives and evaluation (the same routes and settings).
    ln -sfn "$(realpath "$DEMO/drive")" "$d/drive"
    ln -sfn "$(realpath "$DEMO/eval")" "$d/eval"
    continue
  else
    bc="$d/bc"; dagger="$d/dagger"
    /usr/bin/time -f "bc seed $s: %e s wall, %M KB" "$B" train bc --preset tiny --config "$DEMO/bc/config.toml" \
      --set seed="$s" --out "$bc" --resume 2>>"$d/time.log" >/dev/null
    /usr/bin/time -f "dagger seed $s: %e s wall, %M KB" "$B" train dagger --init "$bc" \
      --config "$DEMO/dagger/config.toml" --set seed="$s" --out "$dagger" --resume 2>>"$d/time.log" >/dev/null
  fi
  "$B" drive --model bc="$bc" --model dagger="$dagger" --split test --routes "$routes" --duration "$duration" \
    --noise-scale 0 --seed 0 --animate 0 --out "$d/drive" >/dev/null 2>&1
  "$B" eval --data "$DEMO/data" --split test --model bc="$bc" --model dagger="$dagger" --out "$d/eval" >/dev/null 2>&1
done
python3 scripts/paired_seeds.py "$OUT" "${SEEDS[@]}" | tee "$OUT/SUMMARY.md"
