#!/usr/bin/env bash
# The prepared GPU check: on a machine with one NVIDIA GPU and the driver (no Rust toolchain,
# no network), from a CUDA build of `pidrive` alone (scripts/setup-gpu-build.sh, then
# `cargo build --release -p pidrive --features cuda`; scripts/build-gpu.sh packs it as
# gpu-bin/pidrive.xz, which travels with the working tree).
#   1. parity on the GPU: LeRobot's tiny fixture, and the tiny and small device-check fixtures
#      made on the CPU (seeded random weights and inputs; f32, relative error < 1e-3 passes);
#   2. `bench model` on the GPU: tiny and small training steps and inference, then π0.5 at full
#      size with LoRA (rank 32, α 64) — a training step at batch 8 and 32 and the latency of one
#      camera, 10 Euler steps, batch 1;
#   3. `bench serve` on the GPU (small, 1 and 4 clients).
# Each step has its own time limit and the check goes on after a failure (it is recorded); the
# peak GPU memory of each step is sampled with nvidia-smi every 100 ms. Budget: < 8 minutes on
# one H100. Results: $OUT (or benches/results) /<date>-gpu-check.md and gpu-check.jsonl.
# Usage: scripts/gpu-check.sh [BINARY]   (default: gpu-bin/pidrive, unpacked from gpu-bin/pidrive.xz)
set -uo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-}
if [ -z "$BIN" ]; then
    [ -x gpu-bin/pidrive ] || { xz -dkf gpu-bin/pidrive.xz && chmod +x gpu-bin/pidrive; }
    BIN=gpu-bin/pidrive
fi
DEST=${OUT:-benches/results}
mkdir -p "$DEST"
raw="$DEST/gpu-check.jsonl"
report="$DEST/$(date +%F)-gpu-check.md"
: > "$raw"
work=$(mktemp -d); trap 'rm -rf "$work"; kill "$(jobs -p)" 2>/dev/null' EXIT
FIX=crates/model/tests/fixtures

# step NAME SECONDS CMD...: runs CMD with a limit, keeps its JSON lines, its peak GPU memory
# and its exit status.
step() {
    local name=$1 limit=$2; shift 2
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 > "$work/$name.mem" 2>/dev/null &
    local sampler=$! start=$SECONDS
    timeout "$limit" "$@" > "$work/$name.out" 2> "$work/$name.err"
    local rc=$?
    kill "$sampler" 2>/dev/null; wait "$sampler" 2>/dev/null
    local peak; peak=$(sort -n "$work/$name.mem" 2>/dev/null | tail -1)
    local results; results=$(grep '^{' "$work/$name.out" | paste -sd, -)
    local tail=""; [ "$rc" -ne 0 ] && tail=$(tail -3 "$work/$name.err" | tr '"\\\t' "'/ " | paste -sd' ' -)
    printf '{"step": "%s", "rc": %d, "seconds": %d, "peak_gpu_mib": %d, "results": [%s], "stderr_tail": "%s"}\n' \
        "$name" "$rc" "$((SECONDS - start))" "${peak:-0}" "$results" "$tail" >> "$raw"
    echo "$name: rc $rc, $((SECONDS - start)) s, peak ${peak:-?} MiB" >&2
}

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$work/gpu.txt" 2>&1
echo "GPU: $(cat "$work/gpu.txt")" >&2
"$BIN" --version >&2 || { echo "error: $BIN does not run here" >&2; exit 1; }

step parity_lerobot_tiny 60 "$BIN" model parity --device cuda --config "$FIX/parity_tiny/config.json" \
    --weights "$FIX/parity_tiny/weights.safetensors" --inputs "$FIX/parity_tiny/inputs.safetensors" \
    --out "$work/parity.safetensors" --reference "$FIX/parity_tiny/outputs.safetensors"
for preset in tiny small; do
    step "device_check_$preset" 90 "$BIN" model device-check --preset $preset --seed 0 --device cuda \
        --reference "$FIX/device_check/$preset-seed0.safetensors"
done
step bench_tiny 60 "$BIN" bench model --preset tiny --batch 8 --iters 5 --device cuda
step bench_small 90 "$BIN" bench model --preset small --batch 32 --iters 5 --device cuda
step bench_pi05_lora_b8 150 "$BIN" bench model --preset pi05 --finetune lora --batch 8 --iters 3 --device cuda
step bench_pi05_lora_b32 120 "$BIN" bench model --preset pi05 --finetune lora --batch 32 --iters 2 \
    --device cuda
step serve_small 60 "$BIN" bench serve --random-init small --device cuda --clients 1,4 --requests 40

# The report, in shell (the GPU machine may have no Python): one row per step.
{
    echo "# GPU check"
    echo
    echo "$(date -u +%FT%TZ), GPU: $(cat "$work/gpu.txt"); $("$BIN" --version)."
    echo "Command: \`scripts/gpu-check.sh\` (f32 throughout). Peak GPU memory sampled every 100 ms by nvidia-smi."
    echo "Each row's JSON is what the command printed (\`gpu-check.jsonl\` has them whole)."
    echo
    echo "| step | JSON line |"
    echo "|---|---|"
    while IFS= read -r line; do
        step=$(sed -n 's/^{"step": "\([^"]*\)".*/\1/p' <<< "$line")
        echo "| $step | \`$line\` |"
    done < "$raw"
} | tee "$report"
echo "wrote $report and $raw" >&2
