#!/usr/bin/env bash
# From the BC of docs/results/dagger-rounds-2026-12-25 (its prepare.sh: data D, tower, BC seed 0):
# three-round DAgger with label_collisions = true for training seeds 0-2, beside that page's
# dagger3-s0/1/2 (the same recipe without it), then one drive on the 108 validation routes
# (r3_s0 drives again as a check: its per-route rows are byte-identical to that page's), the arm
# with keyframe weights at α = 10 too (seeds 0-2), the screen with three times the steps per
# round (seed 0), and the probes. Run from that page's working directory.
set -euo pipefail
cd "${1:-.}"
B=pidrive
run() { # out seed extra...
  out=$1; seed=$2; shift 2
  [ -f $out/.done ] && return 0
  $B train dagger --init bc --data D --out $out --set seed=$seed \
    --set rounds=3 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set curvature_loss_weight=4.0 --set batch_size=8 --set label_collisions=true "$@" && touch $out/.done
}
run lc-r3-s0 0
run lc-r3-s1 1
run lc-r3-s2 2
for s in 0 1 2; do run lckf10-r3-s$s $s --set keyframe_weight=10.0; done
run lc3k-r3-s0 0 --set steps_per_round=3000
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-lc \
  --model r3_s0=dagger3-s0/checkpoints/step-003000 \
  --model lc_r3_s0=lc-r3-s0/checkpoints/step-003000 --model lc_r3_s1=lc-r3-s1/checkpoints/step-003000 \
  --model lc_r3_s2=lc-r3-s2/checkpoints/step-003000
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-lckf10 \
  --model lckf10_r3_s0=lckf10-r3-s0/checkpoints/step-003000
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-lckf10b \
  --model lckf10_r3_s1=lckf10-r3-s1/checkpoints/step-003000 --model lckf10_r3_s2=lckf10-r3-s2/checkpoints/step-003000
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-lc3k \
  --model lc3k_r3_s0=lc3k-r3-s0/checkpoints/step-009000
# The probes: the lead routes of the first 18 (the labels run through collisions), and each
# policy on each round's braking surprises in its data (own camera, black frame).
PROBE_LABEL_COLLISIONS=1 cargo run --release -p pidrive --example probe_drive -- lc-r3-s0/checkpoints/step-003000 18 val lead
for m in lc-r3-s0/checkpoints/step-003000 lckf10-r3-s0/checkpoints/step-003000 lc3k-r3-s0/checkpoints/step-009000; do
  for r in 01 02 03; do
    cargo run --release -p pidrive --example probe_drive -- $m clips ${m%%/*}/rounds/round-$r train | tail -2
  done
done
