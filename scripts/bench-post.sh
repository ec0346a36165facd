#!/usr/bin/env bash
# Post-training throughput on this machine: GRPO rollouts and updates (scenes/s) and DPO judging
# and updates, from short runs of the `tiny` preset started from a BC checkpoint. Reads the
# per-step `train/rollout_scenes_per_s`, `train/update_scenes_per_s` and `judge_s` of metrics.jsonl
# (older runs' bare names too; steps after the first two, which include warm-up). Writes benches/results/<date>-post.md.
#
#   scripts/bench-post.sh BC_RUN DATA [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
BC=${1:?BC run}; DATA=${2:?data set}; STEPS=${3:-12}
cargo build --release -p pidrive >/dev/null
out="benches/results/$(date +%F)-post.md"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"${CARGO_TARGET_DIR:-target}/release/pidrive" train grpo --init "$BC" --data "$DATA" --out "$tmp/grpo" --set steps="$STEPS" \
  --set eval_every=1000 --set eval_scenes=1 >/dev/null 2>&1
"${CARGO_TARGET_DIR:-target}/release/pidrive" train dpo --init "$BC" --data "$DATA" --out "$tmp/dpo" --set steps="$STEPS" \
  --set eval_every=1000 --set eval_scenes=1 >/dev/null 2>&1
python3 - "$tmp" "$STEPS" <<'PY' | tee "$out"
import json, statistics, subprocess, sys
tmp, steps = sys.argv[1], int(sys.argv[2])
def rows(run, key):
    out = []
    for l in open(f"{tmp}/{run}/metrics.jsonl"):
        d = json.loads(l)
        # Namespaced keys (train/...) as trainers write them; the bare names of older runs.
        for k in list(d):
            if k.startswith("train/"):
                d.setdefault(k[len("train/"):], d[k])
        if key in d and d["step"] > 2:
            out.append(d)
    return out
g = rows("grpo", "rollout_scenes_per_s")
d = rows("dpo", "judge_s")
cpu = subprocess.run(["bash", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"], capture_output=True, text=True).stdout.strip()
load = open("/proc/loadavg").read().split()[:3]
print("# Post-training throughput (tiny preset)\n")
print(f"{subprocess.run(['date','-u','+%FT%TZ'],capture_output=True,text=True).stdout.strip()}, "
      f"{subprocess.run(['nproc'],capture_output=True,text=True).stdout.strip()} cores ({cpu}), load average after the runs {' '.join(load)}; "
      f"command: scripts/bench-post.sh; {steps} steps each, medians over steps 3..{steps}.\n")
med = lambda xs: statistics.median(xs)
print("| stage | what | median |\n|---|---|---:|")
print(f"| GRPO rollouts | scenes/s (4 scenes × 8 candidates, 10 Euler steps, reward) | {med([r['rollout_scenes_per_s'] for r in g]):.2f} |")
print(f"| GRPO update | scenes/s (old + reference surrogate, 2 epochs fwd+bwd, 8 × 2 draws per scene) | {med([r['update_scenes_per_s'] for r in g]):.2f} |")
print(f"| DPO candidates + safety judge | s per step (4 scenes × 4 candidates) | {med([r['judge_s'] for r in d]):.2f} |")
print(f"| DPO update | scenes/s (reference + policy surrogate of pairs, anchor, fwd+bwd) | {med([r['update_scenes_per_s'] for r in d if 'update_scenes_per_s' in r]):.2f} |")
PY
echo "wrote $out"
