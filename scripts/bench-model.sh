#!/usr/bin/env bash
# π0.5 speed: pidrive (burn, Flex CPU) beside LeRobot 0.4.4's PyTorch PI05 at the same config, in
# the same run. Needs the LeRobot venv (../shared/tools/lerobot-peer/setup.sh VENV).
# Usage: scripts/bench-model.sh [VENV] [--full]   (--full adds the pi05 size, inference only, f32)
# Writes benches/results/<date>-model.md.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-../.venv-lerobot}
FULL=${2:-}
PY="$VENV/bin/python"
cargo build --release -p pidrive >/dev/null
out="benches/results/$(date +%F)-model.md"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
row() { # preset batch extra-args
  ./target/release/pidrive model info --preset "$1" --json > "$tmp/$1.json"
  ours=$(./target/release/pidrive bench model --preset "$1" --batch "$2" --iters "${ITERS:-5}" $3)
  ref=$("$PY" scripts/bench_lerobot.py "$tmp/$1.json" --batch "$2" --iters "${ITERS:-5}" ${4:-} 2>/dev/null | tail -1)
  python3 - "$1" "$ours" "$ref" <<'PY'
import json, sys
p, a, b = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
def cell(k):
    if k not in a or k not in b: return "– | – | –"
    return f"{a[k]:.1f} | {b[k]:.1f} | {b[k]/a[k]:.2f}×"
print(f"| {p} | {cell('infer_ms')} | {cell('train_step_ms')} |")
PY
}
{
  echo "# π0.5 speed on this CPU: pidrive (burn 0.22 Flex) vs LeRobot 0.4.4 PyTorch PI05"
  echo
  echo "$(date -u +%FT%TZ), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), 2 threads each, f32."
  echo "Command: scripts/bench-model.sh. Inference = sample_actions (1 image, prompt, 10 Euler steps, prefix KV cached, batch 1);"
  echo "train step = flow-matching loss forward + backward + AdamW (β 0.9/0.95), batch 8, full fine-tune. Median of 5 after a warm-up."
  echo "Ratio = reference time / ours (> 1: we are faster)."
  echo
  echo "| preset | ours infer ms | LeRobot infer ms | ratio | ours train-step ms | LeRobot train-step ms | ratio |"
  echo "|---|---:|---:|---:|---:|---:|---:|"
  row tiny 8 ""
  row small 8 ""
  if [ "$FULL" = "--full" ]; then ITERS=1 row pi05 1 "--inference-only" "--inference-only --full-size"; fi
} | tee "$out"
echo "wrote $out"
