#!/usr/bin/env bash
# Import speed of `pidrive import pai` on a synthetic PhysicalAI-AV copy of realistic size
# (scripts/make_pai_fixture.py: 20 s clips, 100 Hz egomotion, 1080p 30 fps H.264), per thread
# count. Writes benches/results/<date>-import.md, with the machine load (uptime) before each run.
# usage: scripts/bench-import.sh [CLIPS (16)] [THREADS… (1 2)]
set -euo pipefail
cd "$(dirname "$0")/.."
clips="${1:-16}"; shift || true
threads=("${@:-1 2}"); threads=(${threads[@]})
cargo build --release -p pidrive >/dev/null
bin="${CARGO_TARGET_DIR:-target}/release/pidrive"
out="benches/results/$(date +%F)-import.md"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 scripts/make_pai_fixture.py --out "$tmp/pai" --clips "$clips" >/dev/null
{
  echo "# Import speed: pidrive import pai"
  echo
  echo "$(date -u +%FT%TZ), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), command: scripts/bench-import.sh $clips ${threads[*]}"
  echo "Fixture: $clips clips of 20 s (scripts/make_pai_fixture.py), 1920x1080 30 fps H.264 (key frame every 1 s),"
  echo "100 Hz egomotion; $(du -sh "$tmp/pai" | cut -f1) on disk. Defaults: t0 every 2 s (7 per clip), images 640 px wide,"
  echo "geometric labels. Clips/s include zip and parquet reads, the spline, seeking and decoding 7 frames, scaling,"
  echo "PNG encoding, the (a, κ) fit and the shard write."
  echo
  echo "| threads | clips | samples | wall s | clips/s | samples/s | load before (1/5/15 min) |"
  echo "|---:|---:|---:|---:|---:|---:|---|"
  for t in "${threads[@]}"; do
    load=$(uptime | sed 's/.*load average: //')
    rm -rf "$tmp/out"
    start=$(date +%s.%N)
    "$bin" import pai --root "$tmp/pai" --out "$tmp/out" --threads "$t" > "$tmp/summary.txt" 2>/dev/null
    end=$(date +%s.%N)
    python3 - "$tmp/out/import_summary.json" "$t" "$start" "$end" "$load" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); wall = float(sys.argv[4]) - float(sys.argv[3])
print(f"| {sys.argv[2]} | {s['clips_imported']} | {s['samples']} | {wall:.1f} | {s['clips_imported']/wall:.2f} | {s['samples']/wall:.1f} | {sys.argv[5]} |")
PY
  done
  echo
  echo "Shards: $(du -sh "$tmp/out" | cut -f1) for $clips clips."
} | tee "$out"
echo "wrote $out"
