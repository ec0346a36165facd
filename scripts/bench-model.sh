#!/usr/bin/env bash
# π0.5 speed: pidrive (burn, Flex CPU) beside LeRobot 0.4.4's PyTorch PI05 at the same config, in
# the same run. The reference runs in VENV, which scripts/reference/setup-lerobot.sh builds if it is
# not there yet (from PyPI).
# Usage: scripts/bench-model.sh [VENV] [--full]   (--full adds the pi05 size, inference only, f32)
# Writes benches/results/<date>-model.md (or $BENCH_OUT).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv-lerobot}
FULL=${2:-}
PY="$VENV/bin/python"
scripts/reference/setup-lerobot.sh "$VENV"
cargo build --release -p pidrive >/dev/null
pidrive="${CARGO_TARGET_DIR:-target}/release/pidrive"
out="${BENCH_OUT:-benches/results/$(date +%F)-model.md}"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
# One table row (two with the replicas' training step). The machine's speed drifts by up to 1.7×
# between minutes (measured: LeRobot's tiny training step 116–195 ms), so ours and the reference
# alternate ROUNDS times (default 3) and each cell is the median over the rounds.
row() { # preset batch extra-args [reference-extra-args]
  "$pidrive" model info --preset "$1" --json > "$tmp/$1.json"
  : > "$tmp/ours"; : > "$tmp/ref"; : > "$tmp/two"
  for _ in $(seq "${ROUNDS:-3}"); do
    "$pidrive" bench model --preset "$1" --batch "$2" --iters "${ITERS:-5}" $3 >> "$tmp/ours"
    "$PY" scripts/bench_lerobot.py "$tmp/$1.json" --batch "$2" --iters "${ITERS:-5}" ${4:-} 2>/dev/null | tail -1 >> "$tmp/ref"
    # The training step on two data-parallel replicas (the trainer's `data_parallel = 2`).
    if [ -z "${3:-}" ]; then
      "$pidrive" bench model --preset "$1" --batch "$2" --iters "${ITERS:-5}" --replicas 2 >> "$tmp/two"
    fi
  done
  python3 - "$1" "$tmp/ours" "$tmp/ref" "$tmp/two" <<'PY'
import json, statistics, sys
p = sys.argv[1]
load = lambda f: [json.loads(l) for l in open(f) if l.strip()]
a, b, c = load(sys.argv[2]), load(sys.argv[3]), load(sys.argv[4])
med = lambda rows, k: statistics.median(r[k] for r in rows) if rows and all(k in r for r in rows) else None
def cell(rows, k):
    x, y = med(rows, k), med(b, k)
    if x is None or y is None: return "– | – | –"
    return f"{x:.1f} | {y:.1f} | {y/x:.2f}×"
print(f"| {p} | {cell(a, 'infer_ms')} | {cell(a, 'train_step_ms')} |")
if c:
    print(f"| {p}, 2 replicas | – | – | – | {cell(c, 'train_step_ms')} |")
PY
}
{
  echo "# π0.5 speed on this CPU: pidrive (burn 0.22 Flex) vs LeRobot 0.4.4 PyTorch PI05"
  echo
  echo "$(date -u +%FT%TZ), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), 2 threads each, f32."
  echo "Machine as pidrive reads it: $("$pidrive" bench model --preset debug --iters 1 --inference-only | python3 -c 'import json, sys; print(json.load(sys.stdin)["machine"])')."
  echo "Command: scripts/bench-model.sh. Inference = sample_actions (1 image, prompt, 10 Euler steps, prefix KV cached, batch 1);"
  echo "train step = flow-matching loss forward + backward + AdamW (β 0.9/0.95), batch 8, full fine-tune. Median of 5 after a warm-up,"
  echo "then the median over ${ROUNDS:-3} alternating rounds of ours and the reference."
  echo "\"2 replicas\": the same batch-8 step on two data-parallel replicas (\`pidrive bench model --replicas 2\`, the trainer's \`data_parallel = 2\`)."
  echo "Ratio = reference time / ours (> 1: we are faster)."
  echo
  echo "| preset | ours infer ms | LeRobot infer ms | ratio | ours train-step ms | LeRobot train-step ms | ratio |"
  echo "|---|---:|---:|---:|---:|---:|---:|"
  row tiny 8 ""
  row small 8 ""
  if [ "$FULL" = "--full" ]; then ROUNDS=1 ITERS=1 row pi05 1 "--inference-only" "--inference-only --full-size"; fi
} | tee "$out"
echo "wrote $out"
