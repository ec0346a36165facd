#!/usr/bin/env bash
# The demo's BC recipe with two of its choices undone, three training seeds each, beside the
# recipe itself (bc, bc-s1, bc-s2 of docs/results/dagger-rounds-2026-12-25: its prepare.sh made
# the data D, the tower and BC seed 0; seeds 1 and 2 are the same command with seed=1, 2). Run
# from that page's working directory.
set -euo pipefail
cd "${1:-.}"
B=pidrive
T=vision/checkpoints/step-001000/model.safetensors
bc() { # out seed extra...
  out=$1; seed=$2; shift 2
  [ -f $out/.done ] && return 0
  $B train bc --preset tiny --out $out --set data=\"D\" --set steps=5000 --set batch_size=8 --set seed=$seed \
    --set warmup_steps=200 --set eval_every=250 --set eval_batches=16 --set save_every=500 --set data_parallel=2 \
    --set curvature_loss_weight=4.0 --set scene_loss_weight=1.0 "$@" && touch $out/.done
}
for s in 0 1 2; do bc ema0-s$s $s --set ema_decay=0.0 --set freeze_vision=true --set init_checkpoint=\"$T\"; done
for s in 0 1 2; do bc novis-s$s $s --set ema_decay=0.999 --set freeze_vision=false; done
M=""
for a in ema0 novis; do for s in 0 1 2; do M="$M --model ${a}_s$s=$a-s$s"; done; done
$B eval --data D --split val --noise-scale 0 --out eval-bcab --model bc_s0=bc --model bc_s1=bc-s1 --model bc_s2=bc-s2 $M
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-bcab $M
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-bcbase --model bc_s0=bc --model bc_s1=bc-s1 --model bc_s2=bc-s2
# per_route.csv here: drive-bcab's rows and drive-bcbase's bc_s* rows.
