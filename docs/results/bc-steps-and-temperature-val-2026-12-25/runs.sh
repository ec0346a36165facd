#!/usr/bin/env bash
# BC step count and the closed loop's sampling temperature, on the validation split and the 108
# validation routes. Run from the working directory of docs/results/dagger-rounds-2026-12-25
# (its data D, tower vision/, BC seeds bc, bc-s1, bc-s2 of 5,000 steps from bc-recipe-val-2026-12-25,
# and three-round DAgger seeds dagger3-s0..2 from bc).
set -euo pipefail
cd "${1:-.}"
B=${B:-pidrive}
V=vision/checkpoints/step-001000/model.safetensors
# The demo's BC recipe at 15,000 steps instead of 5,000, seeds 0-2 (everything else as bc, bc-s1, bc-s2).
for s in 0 1 2; do
  [ -f bc15k-s$s/.done ] || { $B train bc --preset tiny --out bc15k-s$s --set data=\"D\" --set steps=15000 \
    --set batch_size=8 --set seed=$s --set warmup_steps=200 --set eval_every=250 --set eval_batches=16 \
    --set save_every=500 --set data_parallel=2 --set ema_decay=0.999 --set curvature_loss_weight=4.0 \
    --set freeze_vision=true --set init_checkpoint=\"$V\" --set scene_loss_weight=1.0 && touch bc15k-s$s/.done; }
done
BC="--model bc_s0=bc --model bc_s1=bc-s1 --model bc_s2=bc-s2"
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-steps $BC \
  --model bc15k_s0=bc15k-s0 --model bc15k_s1=bc15k-s1 --model bc15k_s2=bc15k-s2
for n in 0 1; do
  $B eval --data D --split val --noise-scale $n --out eval-noise$n $BC \
    --model bc15k_s0=bc15k-s0 --model bc15k_s1=bc15k-s1 --model bc15k_s2=bc15k-s2
done
# The demo's three-round DAgger from the 15,000-step BC of seed 0, DAgger seeds 0-2; each drives its final round.
for s in 0 1 2; do
  d=dagger3-bc15k-s$s
  [ -f $d/.done ] || { $B train dagger --init bc15k-s0 --data D --out $d --set seed=$s \
    --set rounds=3 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set curvature_loss_weight=4.0 --set batch_size=8 && touch $d/.done; }
done
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out drive-dagger-from-bc15k \
  --model d15k_s0=dagger3-bc15k-s0/checkpoints/step-003000 --model d15k_s1=dagger3-bc15k-s1/checkpoints/step-003000 \
  --model d15k_s2=dagger3-bc15k-s2/checkpoints/step-003000
# The sampling temperature: the same policies (run directories: BC's and DAgger's best/) at noise scale 0, 0.5 and 1.
D3="--model dagger3_s0=dagger3-s0 --model dagger3_s1=dagger3-s1 --model dagger3_s2=dagger3-s2"
for n in 0 0.5 1; do
  $B drive --split val --routes 108 --noise-scale $n --animate 0 --out drive-noise$n $BC $D3
done
S=paired_stats.py
python3 $S drive-steps/per_route.csv:bc drive-steps/per_route.csv:bc15k
python3 $S eval-noise0/per_clip.csv:bc eval-noise0/per_clip.csv:bc15k
python3 $S eval-noise1/per_clip.csv:bc eval-noise1/per_clip.csv:bc15k
python3 $S drive-steps/per_route.csv:bc15k_s0!:bc15k_s0 drive-dagger-from-bc15k/per_route.csv:d15k
for p in bc dagger3; do
  python3 $S drive-noise0/per_route.csv:$p:${p}_noise0 drive-noise0.5/per_route.csv:$p:${p}_noise0.5 \
    drive-noise1/per_route.csv:$p:${p}_noise1
done
# DAgger from the fitted BC against the rounds page's three- and six-round DAgger from the 5,000-step BC.
R=../dagger-rounds-2026-12-25/per_route.csv
python3 $S $R:r3 drive-dagger-from-bc15k/per_route.csv:d15k
python3 $S $R:r6 drive-dagger-from-bc15k/per_route.csv:d15k
