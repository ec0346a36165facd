#!/usr/bin/env bash
# Every round's checkpoint of the six three-round DAgger runs of docs/results/camera-128-2026-12-25
# (64 px in ./64, 128 px in ./128) on 54 validation routes of route seed 1, which no run selected
# on; then the rounds those routes or the runs' own 18 selection routes picked, on the 108
# validation routes of route seed 0 that every page scores on.
set -euo pipefail
cd "${1:-.}"
B=pidrive
args=()
for size in 64 128; do
  for s in 0 1 2; do
    for k in 0 1 2 3; do
      args+=(--model "r3_${size}_s${s}_k$k=$size/dagger3-s$s/checkpoints/step-00${k}000")
    done
  done
done
$B drive --split val --seed 1 --routes 54 --noise-scale 0 --animate 0 --out sel-seed1 "${args[@]}"
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out sel-seed0 \
  --model r3_64_s0_k1=64/dagger3-s0/checkpoints/step-001000 --model r3_64_s1_k1=64/dagger3-s1/checkpoints/step-001000 \
  --model r3_64_s2_k2=64/dagger3-s2/checkpoints/step-002000 --model r3_128_s0_k2=128/dagger3-s0/checkpoints/step-002000 \
  --model r3_128_s1_k1=128/dagger3-s1/checkpoints/step-001000 --model r3_128_s2_k2=128/dagger3-s2/checkpoints/step-002000
python3 "$(dirname "$0")/selection_stats.py" sel-seed1/per_route.csv sel-seed0/per_route.csv \
  "$(dirname "$0")/../camera-128-2026-12-25/per_route.csv" 64/dagger3-s0 64/dagger3-s1 64/dagger3-s2 \
  128/dagger3-s0 128/dagger3-s1 128/dagger3-s2
