#!/usr/bin/env bash
# The 128 px arm beside docs/results/dagger-rounds-2026-12-25 (whose prepare.sh and dagger-runs.sh
# made the 64 px side in ./64: data D, tower, BC seed 0, three-round DAgger seeds 0-2).
# Here: the same pipeline at 128 px in 16 px patches in ./128, BC seeds 1 and 2 at both sizes,
# three-round DAgger seeds 0-2 from each size's seed-0 BC, then the drives on 108 validation routes.
set -euo pipefail
cd "${1:-.}"
B=pidrive
R="--set image_size=128 --set patch_size=16"
bc() { # out data tower seed extra...
  out=$1; data=$2; tower=$3; seed=$4; shift 4
  [ -f $out/.done ] && return 0
  $B train bc --preset tiny --out $out --set data=\"$data\" --set steps=5000 --set batch_size=8 --set seed=$seed \
    --set warmup_steps=200 --set eval_every=250 --set eval_batches=16 --set save_every=500 --set data_parallel=2 \
    --set ema_decay=0.999 --set curvature_loss_weight=4.0 --set freeze_vision=true \
    --set init_checkpoint=\"$tower\" --set scene_loss_weight=1.0 "$@" && touch $out/.done
}
dagger() { # out init data seed
  [ -f $1/.done ] && return 0
  $B train dagger --init $2 --data $3 --out $1 --set seed=$4 \
    --set rounds=3 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set curvature_loss_weight=4.0 --set batch_size=8 && touch $1/.done
}
mkdir -p 128
[ -f 128/D/manifest.json ] || $B synth --out 128/D --train 8000 --val 200 --test 200 --seed 0 --width 128 --height 128
[ -f 128/vision/.done ] || { $B train vision --preset tiny --out 128/vision --set data=\"128/D\" --set seed=0 \
  --set steps=1000 --set batch_size=32 --set warmup_steps=100 --set eval_every=250 --set save_every=500 $R && touch 128/vision/.done; }
T128=128/vision/checkpoints/step-001000/model.safetensors
T64=64/vision/checkpoints/step-001000/model.safetensors
for s in 0 1 2; do bc 128/bc-s$s 128/D $T128 $s $R; done
for s in 1 2; do bc 64/bc-s$s 64/D $T64 $s; done
for s in 0 1 2; do dagger 128/dagger3-s$s 128/bc-s0 128/D $s; done
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive \
  --model bc_64_s0=64/bc --model bc_64_s1=64/bc-s1 --model bc_64_s2=64/bc-s2 \
  --model bc_128_s0=128/bc-s0 --model bc_128_s1=128/bc-s1 --model bc_128_s2=128/bc-s2 \
  --model r3_64_s0=64/dagger3-s0/checkpoints/step-003000 --model r3_64_s1=64/dagger3-s1/checkpoints/step-003000 \
  --model r3_64_s2=64/dagger3-s2/checkpoints/step-003000 \
  --model r3_128_s0=128/dagger3-s0/checkpoints/step-003000 --model r3_128_s1=128/dagger3-s1/checkpoints/step-003000 \
  --model r3_128_s2=128/dagger3-s2/checkpoints/step-003000
python3 "$(dirname "$0")/camera_stats.py" drive/per_route.csv
