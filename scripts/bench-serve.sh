#!/usr/bin/env bash
# `pidrive serve` end to end over loopback: p50/p99 latency and throughput with 1, 4 and 16
# concurrent clients (Rust tokio-tungstenite clients in the same process, one request in flight
# each, as openpi's client), tiny preset with random weights. --full adds the full-size pi05
# (random weights, 1 client, 2 timed requests; ~13 GB of RAM, minutes). Then the same server under
# attack: 8 abusive clients sending bad requests back to back (`--abusive 8`), 64 silent sockets
# beside the good clients (`--idle 64 --max-clients 80`), and 64 silent sockets holding all 64
# default slots, which the idle timeout (3 s here) frees.
# Usage: scripts/bench-serve.sh [--full]   Writes benches/results/<date>-serve.md.
set -euo pipefail
cd "$(dirname "$0")/.."
FULL=${1:-}
BIN="${CARGO_TARGET_DIR:-target}/release/pidrive"
cargo build --release -p pidrive >/dev/null
out="benches/results/$(date +%F)-serve.md"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
load_before=$(cut -d' ' -f1-3 /proc/loadavg)
"$BIN" bench serve --random-init tiny --clients 1,4,16 --requests "${REQUESTS:-160}" > "$tmp/tiny.jsonl"
if [ "$FULL" = "--full" ]; then
  /usr/bin/time -v "$BIN" bench serve --random-init pi05 --clients 1 --requests 2 > "$tmp/pi05.jsonl" 2> "$tmp/pi05.time"
fi
BENCH=("$BIN" bench serve --random-init tiny --requests "${REQUESTS:-160}")
/usr/bin/time -v "${BENCH[@]}" --clients 1,4 --abusive 8 > "$tmp/abusive.jsonl" 2> "$tmp/abusive.time"
"${BENCH[@]}" --clients 1,4 --idle 64 --max-clients 80 > "$tmp/idle.jsonl"
"${BENCH[@]}" --clients 1 --idle 64 --idle-timeout-s 3 > "$tmp/idle-full.jsonl"
load_after=$(cut -d' ' -f1-3 /proc/loadavg)
python3 - "$tmp" "$load_before" "$load_after" "$(nproc)" "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" <<'PY' | tee "$out"
import json, os, re, sys, datetime
tmp, before, after, cores, cpu = sys.argv[1:6]
rows = [json.loads(l) for f in ["tiny.jsonl", "pi05.jsonl"] if os.path.exists(f"{tmp}/{f}") for l in open(f"{tmp}/{f}")]
print("# `pidrive serve` latency and throughput over loopback\n")
print(f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%dT%H:%M:%SZ}, {cores} cores ({cpu}), CPU only (burn Flex, f32); no GPU.")
print("Command: `scripts/bench-serve.sh` (`pidrive bench serve --random-init tiny --clients 1,4,16`). Server and clients in one")
print("process on 127.0.0.1; clients are Rust (tokio-tungstenite), one request in flight each, as openpi's client; each request")
print("carries a 224×224×3 uint8 frame (resized to the model's size), a float32 state and a command. Random weights (speed")
print("does not depend on them). Latency = client send → reply decoded; `infer ms` = the server's model call for the batch.")
print("Server defaults: batching up to 16, no batching wait, queue 32. Timed requests after one warm-up per client.\n")
print(f"Load average (1/5/15 min) before: {before}; after: {after}.\n")
print("| preset | clients | requests | p50 ms | p99 ms | mean ms | throughput req/s | mean batch | infer ms |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
for r in rows:
    print(f"| {r['preset']} | {r['clients']} | {r['requests']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['mean_ms']:.1f} | {r['throughput_rps']:.2f} | {r['mean_batch']:.1f} | {r['mean_infer_ms']:.1f} |")
attack = [(f, json.loads(l)) for f in ["abusive.jsonl", "idle.jsonl", "idle-full.jsonl"] for l in open(f"{tmp}/{f}")]
print("\n## Under attack\n")
print("Same server and good clients (tiny, one request in flight each). `abusive`: 8 more clients cycling")
print("through 8 bad requests (a million msgpack nils, a 2³²×2³² image, NaN and 1e20 m/s states, 4 KiB of garbage,")
print("40-deep nesting, a text frame, an unknown command) back to back while the level runs; each must get an error")
print("frame, never a reply. `idle`: 64 sockets that finished the handshake and stay silent; `max clients` 80 leaves")
print("room for the good ones, 64 (the default) leaves none until the idle timeout frees the slots; `let in after`")
print("is how long the first good client waited (503s retried every 50 ms).\n")
print("| condition | clients | requests | p50 ms | p99 ms | req/s | idle sockets | max clients | idle timeout s | let in after ms | abusive sent | error frames | closed | answered |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for f, r in attack:
    print(f"| {f.removesuffix('.jsonl')} | {r['clients']} | {r['requests']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['throughput_rps']:.2f} | {r['idle_sockets']} | {r['max_clients']} | {r['idle_timeout_s']:g} | {r['admitted_after_ms']:.0f} | {r['abusive_sent']} | {r['abusive_error_frames']} | {r['abusive_closed']} | {r['abusive_answered']} |")
m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", open(f"{tmp}/abusive.time").read())
if m:
    print(f"\nPeak RSS of the abusive run (server, good and abusive clients in one process): {int(m.group(1)) / 1e3:.0f} MB.")
if os.path.exists(f"{tmp}/pi05.time"):
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", open(f"{tmp}/pi05.time").read())
    if m:
        print(f"\npi05 peak RSS (server and client in one process): {int(m.group(1)) / 1e6:.1f} GB.")
PY
echo "wrote $out"
