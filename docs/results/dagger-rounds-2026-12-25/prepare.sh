#!/usr/bin/env bash
# The demo's data, vision tower and BC (seed 0), then six DAgger rounds of the stronger recipe, seed 0.
set -euo pipefail
cd "${1:-.}"
B=pidrive
[ -f D/manifest.json ] || $B synth --out D --train 8000 --val 200 --test 200 --seed 0 --width 64 --height 64
[ -f vision/.done ] || { $B train vision --preset tiny --out vision --set data=\"D\" --set seed=0 --set steps=1000 --set batch_size=32 --set warmup_steps=100 --set eval_every=250 --set save_every=500 && touch vision/.done; }
V=vision/$(cat vision/latest | tr -d "[:space:]")
echo "tower $V"
[ -f bc/.done ] || { $B train bc --preset tiny --out bc --set data=\"D\" --set steps=5000 --set batch_size=8 --set seed=0 --set warmup_steps=200 --set eval_every=250 --set eval_batches=16 --set save_every=500 --set data_parallel=2 --set ema_decay=0.999 --set curvature_loss_weight=4.0 --set freeze_vision=true --set init_checkpoint=\"$V/model.safetensors\" --set scene_loss_weight=1.0 && touch bc/.done; }
[ -f dagger/.done ] || { $B train dagger --init bc --data D --out dagger --set seed=0 \
    --set rounds=6 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set curvature_loss_weight=4.0 --set batch_size=8 && touch dagger/.done; }
echo done
