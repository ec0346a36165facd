#!/usr/bin/env bash
# Makes `cargo build --release -p pidrive --features cuda` build offline.
#
# burn's CUDA backend pulls in cubecl-llvm (NVPTX), whose build dependency tracel-llvm-bundler
# downloads a prebuilt LLVM 23 unless `<data dir>/tracel/tracel-llvm-23.1.0-4/.tracel-llvm-installed`
# exists; it then links through `<that dir>/bin/llvm-config --link-static`. PyPI's mlc-llvm-static
# (static libraries, headers, an `llvm-config`) with mlc-llvm-static-extra-targets (NVPTX, AMDGPU, …)
# is an LLVM 23.1 with that layout: this script installs both where the bundler looks and marks the
# install done (docs/DESIGN.md §11, "The GPU build"). Idempotent; needs python3 with pip (the
# `llvm-config` it installs is a Python script) and nothing else. The data dir is `$XDG_DATA_HOME`
# or `~/.local/share`, as the bundler's `dirs::data_local_dir`.
set -euo pipefail

LLVM_PACKAGES=(mlc-llvm-static==23.1.1.post0 mlc-llvm-static-extra-targets==23.1.1.post0)
DATA="${XDG_DATA_HOME:-$HOME/.local/share}"
BUNDLE="$DATA/tracel/tracel-llvm-23.1.0-4"     # where tracel-llvm-bundler 23.1.0-4 looks
STAGE="$DATA/tracel/mlc-llvm-static-23.1.1"     # where pip puts the packages
SENTINEL="$BUNDLE/.tracel-llvm-installed"

has_nvptx() {
    [ -x "$BUNDLE/bin/llvm-config" ] \
        && "$BUNDLE/bin/llvm-config" --link-static --targets-built 2>/dev/null | grep -qw NVPTX
}

if [ -f "$SENTINEL" ] && has_nvptx; then
    echo "LLVM for the CUDA build already installed: $BUNDLE ($("$BUNDLE/bin/llvm-config" --version))"
    exit 0
fi

mkdir -p "$DATA/tracel"
if [ ! -d "$STAGE/mlc_llvm_static/static/lib" ]; then
    tmp="$STAGE.partial"
    rm -rf "$tmp"
    python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$tmp" \
        "${LLVM_PACKAGES[@]}"
    mv "$tmp" "$STAGE"
fi

# The bundler's directory is the SDK's prefix; llvm-config resolves its own prefix through the link.
rm -rf "$BUNDLE"
ln -s "$STAGE/mlc_llvm_static/static" "$BUNDLE"
has_nvptx || { echo "error: $BUNDLE/bin/llvm-config lists no NVPTX target" >&2; exit 1; }
touch "$SENTINEL"
echo "LLVM $("$BUNDLE/bin/llvm-config" --version) with NVPTX installed for the CUDA build: $BUNDLE"
echo "now: cargo build --release -p pidrive --features cuda"
