#!/usr/bin/env bash
# Three-round and six-round DAgger (the stronger recipe otherwise) for seeds 0-2 from one BC.
set -euo pipefail
cd "${1:-.}"
B=pidrive
run() { # out seed rounds
  [ -f $1/.done ] && return 0
  $B train dagger --init bc --data D --out $1 --set seed=$2 \
    --set rounds=$3 --set routes_per_round=54 --set steps_per_round=1000 --set lr=3e-4 --set warmup_steps=50 \
    --set val_routes=18 --set data_parallel=2 --set drive_duration_s=10.0 --set noise_scale=0.0 \
    --set curvature_loss_weight=4.0 --set batch_size=8 $( [ -d $1 ] && echo --resume ) && touch $1/.done
}
run dagger3-s0 0 3
run dagger3-s1 1 3
run dagger-s1 1 6
run dagger3-s2 2 3
run dagger-s2 2 6
echo queue-done
