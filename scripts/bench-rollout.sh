#!/usr/bin/env bash
# Closed-loop throughput: `pidrive bench rollout` drives 1, 4, 16 and 64 training routes in
# lockstep (one batched policy call per replanning, 10 Hz), route-steps per second split into
# rendering, the policy and the world, then DAgger's collection on the same routes (β = 0.5,
# the expert labelling every 2nd state). A trained checkpoint drives whole routes; without one a
# random-weight `tiny` model runs (its routes end within seconds, so the lockstep batch shrinks).
# BEFORE=path compares another binary (e.g. an earlier commit's) in the same run: both drive the
# same routes with `pidrive drive` (expert, constant velocity and the checkpoint), alternating,
# and the table gives the policy's ms per route-step and the command's wall time.
# MODEL_NAME names the checkpoint in the file (default: its path).
# Usage: scripts/bench-rollout.sh [CHECKPOINT]   Writes benches/results/<date>-rollout.md.
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=${1:-}
cargo build --release -p pidrive >/dev/null
BIN="${CARGO_TARGET_DIR:-target}/release/pidrive"
out="${BENCH_OUT:-benches/results/$(date +%F)-rollout.md}"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
if [ -n "$CKPT" ]; then model=(--checkpoint "$CKPT"); else model=(--random-init tiny); fi
load_before=$(cut -d' ' -f1-3 /proc/loadavg)
for n in ${SIZES:-1 4 16 64}; do
  "$BIN" bench rollout "${model[@]}" --routes "$n" | sed 's/^{/{"binary":"this",/' >> "$tmp/rows.jsonl"
  if [ -n "${BEFORE:-}" ] && [ -n "$CKPT" ]; then
    for which in before this; do
      bin=$BIN; [ "$which" = before ] && bin=$BEFORE
      start=$(date +%s.%N)
      "$bin" drive --model m="$CKPT" --routes "$n" --split train --animate 0 --out "$tmp/drive-$which-$n" >/dev/null
      python3 -c "import json,sys; r=json.load(open('$tmp/drive-$which-$n/report.json'))['closed_loop']['m']; print(json.dumps({'bench':'drive_cmd','binary':'$which','routes':$n,'infer_ms':r['infer_ms'],'wall_s':float(sys.argv[1])}))" "$(echo "$(date +%s.%N) - $start" | bc)" >> "$tmp/rows.jsonl"
    done
  fi
done
load_after=$(cut -d' ' -f1-3 /proc/loadavg)
python3 - "$tmp/rows.jsonl" "$load_before" "$load_after" "$(nproc)" "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" "${MODEL_NAME:-${CKPT:-random tiny}}" "${BEFORE_NAME:-${BEFORE:-}}" <<'PY' | tee "$out"
import json, sys, datetime
rows_file, before, after, cores, cpu, model, before_name = sys.argv[1:8]
rows = [json.loads(l) for l in open(rows_file) if l.strip()]
print("# Closed-loop rollout throughput\n")
print(f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%dT%H:%M:%SZ}, {cores} cores ({cpu}), CPU only (burn Flex, f32).")
print(f"Command: `scripts/bench-rollout.sh` (`pidrive bench rollout --routes N`), model: {model}. Training route seeds,")
print("10 Hz replanning, 12 s expert drive per route (×1.5 budget), one batched policy call per replanning for every")
print("active route; `ms/step` are per route-step (amortised over the batch). Shares are of the drive's wall time.")
if before_name:
    print(f"`before`: the binary {before_name}, in the same run, alternating with this checkout's.")
print(f"\nLoad average (1/5/15 min) before: {before}; after: {after}.\n")
print("## Lockstep drive\n")
print("| binary | routes | route-steps | route-steps/s | render ms/step | policy ms/step | world ms/step | render | policy | world | other |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for r in rows:
    if r["bench"] != "drive": continue
    print(f"| {r['binary']} | {r['routes']} | {r['route_steps']} | {r['route_steps_per_s']:.1f} | {r['render_ms_per_step']:.2f} | "
          f"{r['policy_ms_per_step']:.2f} | {r['world_ms_per_step']:.3f} | {r['render_share']:.1%} | {r['policy_share']:.1%} | "
          f"{r['world_share']:.1%} | {r['other_share']:.1%} |")
cmp = [r for r in rows if r["bench"] == "drive_cmd"]
if cmp:
    print("\n## `pidrive drive` on the same routes, before and after (expert, constant velocity and the checkpoint)\n")
    print("| binary | routes | policy ms / route-step | command wall s |")
    print("|---|---:|---:|---:|")
    for r in cmp:
        print(f"| {r['binary']} | {r['routes']} | {r['infer_ms']:.2f} | {r['wall_s']:.1f} |")
print("\n## DAgger's collection (β = 0.5 mixture, the expert labels every 2nd replanning state)\n")
print("| routes | route-steps/s | visited states | labelled | label ms/state | labelled states/s | policy | label | render |")
print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for r in rows:
    if r["bench"] != "dagger_collection": continue
    print(f"| {r['routes']} | {r['route_steps_per_s']:.1f} | {r['visited_states']} | {r['labelled_states']} | "
          f"{r['label_ms_per_state']:.1f} | {r['labelled_states_per_s']:.1f} | {r['policy_share']:.1%} | {r['label_share']:.1%} | {r['render_share']:.1%} |")
PY
echo "wrote $out"
