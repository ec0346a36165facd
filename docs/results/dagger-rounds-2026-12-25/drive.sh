#!/usr/bin/env bash
set -euo pipefail
cd "${1:-.}"
B=pidrive
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-rounds --model bc=bc \
  --model r3_s0=dagger3-s0/checkpoints/step-003000 --model r3_s1=dagger3-s1/checkpoints/step-003000 \
  --model r3_s2=dagger3-s2/checkpoints/step-003000 --model r6_s0=dagger/checkpoints/step-006000 \
  --model r6_s1=dagger-s1/checkpoints/step-006000 --model r6_s2=dagger-s2/checkpoints/step-006000
echo drive-done
