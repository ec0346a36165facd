#!/usr/bin/env bash
# Closed-loop GRPO with branched rollouts (cl_advantage = "branch"), screened on one seed: from
# the demo recipe's three-round DAgger (seed 0's final checkpoint, dagger3-s0 of
# docs/results/dagger-rounds-2026-12-25), 20 steps of 2 training routes × 4 branches × 4 copies
# each. Every run drives 36 validation routes of route seed 7 at steps 0, 10 and 20 (in its
# metrics.jsonl); then one drive of the 108 validation routes of route seed 0 (apart from those
# 36) for the init and every run's step 20. Run from that page's working directory.
set -euo pipefail
cd "${1:-.}"
B=${B:-pidrive}
run() { # out extra...
  out=$1; shift
  [ -f $out/.done ] && return 0
  rm -rf $out
  $B train grpo --init dagger3-s0/checkpoints/step-003000 --out $out --set mode=\"closed_loop\" --set seed=0 \
    --set steps=20 --set routes_per_step=2 --set group_size=4 --set cl_duration_s=10.0 \
    --set cl_drive_noise_scale=0.0 --set cl_val_routes=36 --set cl_val_route_seed=7 --set eval_every=10 \
    --set save_every=10 --set warmup_steps=5 --set cl_advantage=\"branch\" "$@" > $out.log 2>&1 && touch $out/.done
}
# Copies cut 4 s after the branch.
run grpo/scr-lr3e-5 --set cl_branch_horizon_s=4.0 --set lr=3e-5
run grpo/scr-pos-lr3e-4 --set cl_branch_horizon_s=4.0 --set cl_positive_advantages_only=true --set lr=3e-4
run grpo/scr-pos-lr1e-4 --set cl_branch_horizon_s=4.0 --set cl_positive_advantages_only=true --set lr=1e-4
# Copies driven to the route's end (the default).
run grpo/fh-pos-lr1e-4 --set cl_branch_horizon_s=0.0 --set cl_positive_advantages_only=true --set lr=1e-4
# ... and the advantage's ε at 0.1 (return units) instead of 1e-4.
run grpo/fh-eps01-lr1e-4 --set cl_branch_horizon_s=0.0 --set adv_eps=0.1 --set lr=1e-4
run grpo/fh-eps01-pos-lr1e-4 --set cl_branch_horizon_s=0.0 --set adv_eps=0.1 --set cl_positive_advantages_only=true --set lr=1e-4
# ... and with the imitation anchor: λ = 1 times the flow loss on 8 clips of the BC data set per
# update epoch.
run grpo/fh-eps01-bc1-lr1e-4 --set cl_branch_horizon_s=0.0 --set adv_eps=0.1 --set lr=1e-4 \
  --set cl_bc_weight=1.0 --set data=\"D\"
run grpo/fh-bc1-lr1e-4 --set cl_branch_horizon_s=0.0 --set lr=1e-4 --set cl_bc_weight=1.0 --set data=\"D\"
m=(--model init_s0=dagger3-s0/checkpoints/step-003000)
for r in scr-lr3e-5 scr-pos-lr1e-4 scr-pos-lr3e-4 fh-pos-lr1e-4 fh-eps01-lr1e-4 fh-eps01-pos-lr1e-4; do
  m+=(--model ${r//-/_}_s0=grpo/$r/checkpoints/step-000020)
done
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out grpo/drive "${m[@]}"
python3 grpo_stats.py grpo/drive scr_lr3e_5 scr_pos_lr1e_4 scr_pos_lr3e_4 fh_pos_lr1e_4 fh_eps01_lr1e_4 fh_eps01_pos_lr1e_4
# The anchored runs beside their unanchored twin, on the same 108 routes.
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out grpo/drive-anchor \
  --model init_s0=dagger3-s0/checkpoints/step-003000 --model fh_eps01_lr1e_4_s0=grpo/fh-eps01-lr1e-4/checkpoints/step-000020 \
  --model fh_eps01_bc1_lr1e_4_s0=grpo/fh-eps01-bc1-lr1e-4/checkpoints/step-000020 \
  --model fh_bc1_lr1e_4_s0=grpo/fh-bc1-lr1e-4/checkpoints/step-000020
python3 grpo_stats.py grpo/drive-anchor fh_eps01_lr1e_4 fh_eps01_bc1_lr1e_4 fh_bc1_lr1e_4
# A later arm: the anchored run with branches only in the 4 s before a failed trunk's end.
run grpo/win4-bc1-lr1e-4-s0 --set cl_branch_horizon_s=0.0 --set lr=1e-4 --set cl_bc_weight=1.0 --set data=\"D\" \
  --set cl_branch_before_failure_s=4.0
$B drive --split val --routes 108 --noise-scale 0 --animate 0 --out grpo/drive-window \
  --model win4_bc1_lr1e_4_s0=grpo/win4-bc1-lr1e-4-s0/checkpoints/step-000020
