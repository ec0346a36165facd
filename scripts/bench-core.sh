#!/usr/bin/env bash
# Benchmarks the geometry core and writes the result to benches/results/<date>-core.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
out="benches/results/$(date +%F)-core.txt"
{
  echo "# pidrive-core benchmarks, $(date -u +%FT%TZ), $(nproc) cores, $(uname -m)"
  echo "# command: scripts/bench-core.sh  (cargo bench -p pidrive-core)"
  cargo bench -p pidrive-core --bench core 2>/dev/null
} | tee "$out"
echo "wrote $out"
