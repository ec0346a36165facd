#!/usr/bin/env bash
# The CUDA binary, built offline, packed for a GPU machine: installs the LLVM the CUDA backend
# links (scripts/setup-gpu-build.sh), builds `pidrive --features cuda` in its own target folder,
# strips it and compresses it with xz into gpu-bin/pidrive.xz (gitignored), the form that
# travels (working tree and carried paths together are limited to 64 MiB). Prints the build's
# wall time and the sizes. Then, on the GPU machine: scripts/gpu-check.sh (it unpacks the binary).
# Usage: scripts/build-gpu.sh    (CUDA_TARGET_DIR: the cargo target folder, default
#        ~/.cache/pidrive-cuda-target)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-gpu-build.sh
target="${CUDA_TARGET_DIR:-$HOME/.cache/pidrive-cuda-target}"
start=$(date +%s)
CARGO_TARGET_DIR="$target" cargo build --release --offline -p pidrive --features cuda
built=$(date +%s)
mkdir -p gpu-bin
cp "$target/release/pidrive" gpu-bin/pidrive
strip gpu-bin/pidrive
xz -T0 -9 -f gpu-bin/pidrive
size() { stat -c %s "$1" | awk '{printf "%.1f MiB", $1 / 1048576}'; }
echo "CUDA build: $((built - start)) s; binary $(size "$target/release/pidrive"), stripped and xz'd $(size gpu-bin/pidrive.xz) (gpu-bin/pidrive.xz)"
echo "linked shared libraries: $(ldd "$target/release/pidrive" | awk '{print $1}' | paste -sd' ')"
