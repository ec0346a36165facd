#!/usr/bin/env bash
# Generation speed of the synthetic world at 224 × 224 and at the tiny preset's 64 × 64, with the
# data statistics of the 64 px run (10,000 clips). Writes benches/results/<date>-synth.md.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p pidrive >/dev/null
out="benches/results/$(date +%F)-synth.md"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
{
  echo "# Synthetic world: generation speed and statistics"
  echo
  echo "$(date -u +%FT%TZ), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), command: scripts/bench-synth.sh"
  echo "Clips/s include simulation, rendering, PNG encoding, the inverse fit and the Parquet write."
  echo
  echo '```'
  "${CARGO_TARGET_DIR:-target}/release/pidrive" synth --out "$tmp/224" --train 1800 --val 100 --test 100 --seed 1 --width 224 --height 224 2>/dev/null | tail -1 | sed 's/^/224x224: /'
  "${CARGO_TARGET_DIR:-target}/release/pidrive" synth --out "$tmp/64" --train 9600 --val 200 --test 200 --seed 0 --width 64 --height 64 --stats 2>/dev/null > "$tmp/stats64.txt"
  tail -1 "$tmp/stats64.txt" | sed 's/^/64x64:   /'
  echo '```'
  sed '$d' "$tmp/stats64.txt"
  echo
  echo "Disk: $(du -sh "$tmp/224" | cut -f1) for 2,000 clips at 224 px; $(du -sh "$tmp/64" | cut -f1) for 10,000 clips at 64 px."
} | tee "$out"
echo "wrote $out"
