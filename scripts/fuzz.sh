#!/usr/bin/env bash
# Coverage-guided fuzzing (libFuzzer, through cargo-fuzz) of the two readers of untrusted bytes:
# `request` (the server's msgpack request decoder, `pidrive_serve::protocol::parse_request`) and
# `shard` (a shard file opened and read, `pidrive_data::shard::ShardFile`). Targets in fuzz/.
#
# cargo-fuzz wants a nightly toolchain for its `-Z` flags; RUSTC_BOOTSTRAP=1 lets the stable one
# take them. AddressSanitizer is on (cargo-fuzz's default), so a memory error in a dependency's
# unsafe code is a crash too. Starting corpora: good and abusive requests (the serve crate's
# `fuzz_seeds` example) and the shards of a small `pidrive synth` data set.
#
# Usage: scripts/fuzz.sh SECONDS [TARGET ...]    (default: request shard, SECONDS each)
# Prints one JSON line per target (executions, crashes, corpus size, seconds); RESULTS=FILE also
# appends them there. Exits non-zero when a target crashed (its input is under fuzz/artifacts/).
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_EACH=${1:?usage: scripts/fuzz.sh SECONDS [TARGET ...]}
shift
TARGETS=("$@")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=(request shard)

command -v cargo-fuzz >/dev/null || cargo install --locked --quiet cargo-fuzz@0.13.2
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"

corpus=fuzz/corpus
mkdir -p "$corpus/request" "$corpus/shard"
if [ -z "$(ls -A "$corpus/request")" ]; then
    # Without the `engine` feature: the example needs the protocol only, not burn.
    cargo run --quiet --release -p pidrive-serve --no-default-features --example fuzz_seeds -- "$corpus/request"
fi
if [ -z "$(ls -A "$corpus/shard")" ]; then
    seeds=$(mktemp -d)
    cargo run --quiet --release -p pidrive -- synth --out "$seeds" --train 16 --val 4 --test 4 \
        --width 16 --height 16 >/dev/null
    for f in "$seeds"/*/shard-*.parquet; do cp "$f" "$corpus/shard/$(basename "$(dirname "$f")")-$(basename "$f")"; done
    rm -rf "$seeds"
fi

# Resident memory is capped at 2 GB; single allocations up to 8 GB are let through, because the
# parquet crate reserves (without touching) what a forged page header claims — 3.6 GB for the input
# in crates/data/tests/fixtures/huge-dictionary-page.parquet, read with 42 MB resident and an error.
status=0
for target in "${TARGETS[@]}"; do
    log=$(mktemp)
    start=$(date +%s)
    rc=0
    # The fuzz crate has its own target folder (instrumented builds must not mix with the others).
    # RUSTC_BOOTSTRAP for this build only: some build scripts (anyhow's) rerun when it changes, so
    # set for the seed builds above it would rebuild the workspace.
    RUSTC_BOOTSTRAP=1 CARGO_TARGET_DIR="$CARGO_TARGET_DIR/fuzz" cargo fuzz run --fuzz-dir fuzz --release "$target" \
        "$corpus/$target" -- -max_total_time="$SECONDS_EACH" -rss_limit_mb=2048 -malloc_limit_mb=8192 -timeout=10 \
        -print_final_stats=1 > "$log" 2>&1 || rc=$?
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
    crashes=$(find "fuzz/artifacts/$target" -type f \( -name 'crash-*' -o -name 'oom-*' -o -name 'timeout-*' \) \
        -newermt "@$start" 2>/dev/null | wc -l)
    row=$(printf '{"target": "%s", "seconds": %d, "executions": %s, "crashes": %d, "corpus_files": %d, "exit": %d, "date": "%s"}' \
        "$target" "$(( $(date +%s) - start ))" "${execs:-0}" "$crashes" "$(ls "$corpus/$target" | wc -l)" "$rc" "$(date -u +%FT%TZ)")
    echo "$row"
    [ -z "${RESULTS:-}" ] || echo "$row" >> "$RESULTS"
    if [ "$rc" -ne 0 ] || [ "$crashes" -ne 0 ]; then
        tail -40 "$log" >&2
        status=1
    fi
    rm -f "$log"
done
exit $status
