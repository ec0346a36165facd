#!/usr/bin/env bash
# From the BC of docs/results/dagger-rounds-2026-12-25 (its prepare.sh: data D, tower, BC seed 0),
# three three-round DAgger arms of seed 0 beside that page's dagger3-s0: the plain flow-loss mean
# (curvature weight 1), keyframe weights (α = 2) and a tower that trains (freeze_vision = false), then one drive of the three on the 108
# validation routes. Run from that page's working directory.
set -euo pipefail
cd "${1:-.}"
B=pidrive
run() { # out extra...
  out=$1; shift
  [ -f $out/.done ] && return 0
  $B train dagger --init bc --data D --out $out --set seed=0 \
    --set rounds=3 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set batch_size=8 "$@" && touch $out/.done
}
run c1-r3-s0 --set curvature_loss_weight=1.0
run kf2-r3-s0 --set curvature_loss_weight=4.0 --set keyframe_weight=2.0
run fv-r3-s0 --set curvature_loss_weight=4.0 --set freeze_vision=false
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-screen \
  --model r3_s0=dagger3-s0/checkpoints/step-003000 --model c1_r3_s0=c1-r3-s0/checkpoints/step-003000 \
  --model kf2_r3_s0=kf2-r3-s0/checkpoints/step-003000 --model fv_r3_s0=fv-r3-s0/checkpoints/step-003000
# What each policy predicts on its own last round's braking surprises (own camera, black frame):
for m in dagger3-s0 kf2-r3-s0 fv-r3-s0; do
  cargo run --release -p pidrive --example probe_drive -- $m/checkpoints/step-003000 clips $m/rounds/round-03 train | tail -2
done
