"""Every failure class of the hardening work, run against one or more `pidrive` binaries: how each
ends (exit code, seconds to exit, the first line of the message), as a markdown table.

Usage: PY=~/.cache/pidrive-openpi-venv/bin/python  # websockets, msgpack, numpy
       $PY scripts/probe_failures.py OUT.md NAME=BINARY [NAME=BINARY ...]
The data cases edit shards with the system python3's pyarrow (as .ci/run installs it). Every
command runs under a time limit (a freeze shows as "killed after N s"); the server cases start
`pidrive serve --random-init debug` on a free loopback port.
"""

import asyncio
import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import msgpack
import numpy as np
import websockets

LIMIT_S = 90


def run(binary, args, limit=LIMIT_S):
    """(exit code or 'killed', seconds, first line of stderr that says something)."""
    t = time.time()
    try:
        p = subprocess.run([binary, *args], capture_output=True, text=True, timeout=limit)
        code, err = p.returncode, p.stderr
    except subprocess.TimeoutExpired as e:
        code, err = f"killed after {limit} s", (e.stderr or b"").decode(errors="replace")
    lines = [l.strip() for l in err.splitlines() if l.strip() and not l.startswith("[")]
    first = next((l for l in lines if "rror" in l or "panicked" in l), lines[-1] if lines else "")
    return code, time.time() - t, first[:160]


def synth(binary, out):
    subprocess.run([binary, "synth", "--out", out, "--train", "16", "--val", "8", "--test", "8",
                    "--width", "32", "--height", "32"], check=True, capture_output=True)


def bc(data, out, *sets):
    args = ["train", "bc", "--preset", "debug", "--out", out, "--set", f'data="{data}"']
    for s in ("steps=6", "eval_every=2", "save_every=2", "batch_size=2", *sets):
        args += ["--set", s]
    return args


def rewrite_manifest(data, edit):
    path = os.path.join(data, "manifest.json")
    m = json.load(open(path))
    edit(m)
    json.dump(m, open(path, "w"), indent=2)


def refresh_checksums(data):
    """Recomputes the manifest's shard checksums (where it has them) after a deliberate edit."""
    def edit(m):
        for split in m["splits"].values():
            for s in split["shards"]:
                if "sha256" in s:
                    s["sha256"] = hashlib.sha256(open(os.path.join(data, s["file"]), "rb").read()).hexdigest()
    rewrite_manifest(data, edit)


def nan_speed(data):
    shard = os.path.join(data, "train", "shard-00000.parquet")
    subprocess.run(["python3", "-c", (
        "import sys, pyarrow.parquet as pq, pyarrow as pa\n"
        "t = pq.read_table(sys.argv[1]); v = t.column('v0_mps').to_pylist(); v[5] = float('nan')\n"
        "t = t.set_column(t.schema.get_field_index('v0_mps'), 'v0_mps', pa.array(v, pa.float64()))\n"
        "pq.write_table(t, sys.argv[1], row_group_size=64)"), shard], check=True)
    refresh_checksums(data)


def flip_byte(data):
    shard = os.path.join(data, "test", "shard-00000.parquet")
    b = bytearray(open(shard, "rb").read())
    b[int(len(b) * 0.4)] ^= 0x10
    open(shard, "wb").write(b)


def list_twice(data):
    rewrite_manifest(data, lambda m: m["splits"]["test"]["shards"].append(dict(m["splits"]["test"]["shards"][0])))


def train_over_test(data):
    shutil.copy(os.path.join(data, "train", "shard-00000.parquet"), os.path.join(data, "test", "shard-00000.parquet"))
    refresh_checksums(data)


def cli_cases(binary, tmp):
    data = os.path.join(tmp, "data")
    synth(binary, data)
    ckpt = os.path.join(tmp, "ckpt")
    subprocess.run([binary, "model", "init", "--preset", "debug", "--out", ckpt], check=True, capture_output=True)
    blocked = os.path.join(tmp, "blocked")
    os.makedirs(blocked)
    open(os.path.join(blocked, "checkpoints"), "w").write("a file where the folder goes")
    yield "trainer: `--set beta1=nan`", run(binary, bc(data, os.path.join(tmp, "b1"), "beta1=nan"))
    yield "trainer: `--set weight_decay=nan`", run(binary, bc(data, os.path.join(tmp, "wd"), "weight_decay=nan"))
    yield "trainer: a file where `checkpoints/` goes", run(binary, bc(data, blocked))
    yield "trainer: diverging (`lr=1e30`)", run(binary, bc(data, os.path.join(tmp, "lr"), "lr=1e30",
                                                           "warmup_steps=1", "grad_clip_norm=1e30"))
    for key in ("grad_clip_norm=0", "beta2=2", "weight_decay=-1"):
        yield f"config: `{key}`", run(binary, bc(data, os.path.join(tmp, key.split("=")[0]), key))
    bad = os.path.join(tmp, "nan-data")
    synth(binary, bad)
    nan_speed(bad)
    yield "data: NaN speed in the train split (row 5)", run(binary, bc(bad, os.path.join(tmp, "nanrun")))
    ev = ["eval", "--split", "test", "--out"]
    yield "`eval --batch 0`", run(binary, ["eval", "--data", data, "--split", "test", "--model", f"bc={ckpt}",
                                           "--batch", "0", "--out", os.path.join(tmp, "e0")])
    for name, edit in (("one flipped byte in a test shard", flip_byte), ("a test shard listed twice", list_twice),
                       ("a train shard copied over the test shard", train_over_test)):
        d = os.path.join(tmp, name.replace(" ", "-"))
        synth(binary, d)
        edit(d)
        yield f"data: {name} (`eval`)", run(binary, [*ev[:1], "--data", d, *ev[1:], os.path.join(d, "ev")])
    yield "`serve --batch-wait-ms 1e300`", run(binary, ["serve", "--random-init", "debug", "--port", "0",
                                                         "--batch-wait-ms", "1e300"], limit=20)
    for fov in ("0", "180", "NaN"):
        yield f"`synth --fov {fov}`", run(binary, ["synth", "--out", os.path.join(tmp, f"fov{fov}"), "--train", "2",
                                                   "--val", "1", "--test", "1", "--fov", fov], limit=30)
    yield "`synth --width 100000`", run(binary, ["synth", "--out", os.path.join(tmp, "wide"), "--train", "2",
                                                 "--val", "1", "--test", "1", "--width", "100000"], limit=30)


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def nd(a):
    a = np.ascontiguousarray(a)
    return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}


def request(speed=8.0, shape=None):
    img = nd(np.full((8, 8, 3), 100, np.uint8))
    if shape:
        img[b"shape"] = shape
    return msgpack.packb({"observation/image": img, "observation/state": nd(np.array([speed, 0, 0, 0], np.float32)),
                          "prompt": "follow lane"})


def rss_mb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1e3
    return float("nan")


async def ask(url, payload, timeout=20):
    """(what came back, seconds)."""
    t = time.time()
    try:
        async with websockets.connect(url, max_size=None, open_timeout=10) as ws:
            await ws.recv()  # metadata
            await ws.send(payload)
            reply = await asyncio.wait_for(ws.recv(), timeout)
    except Exception as e:  # noqa: BLE001 - the probe reports whatever happened
        return f"{type(e).__name__}: {str(e)[:80]}", time.time() - t
    if isinstance(reply, str):
        return f"error frame: {reply[:110]}", time.time() - t
    traj = msgpack.unpackb(reply, strict_map_key=False).get("trajectory")
    far = np.max(np.abs(np.frombuffer(traj[b"data"], np.dtype(traj[b"dtype"])))) if isinstance(traj, dict) else "?"
    return f"reply, trajectory max |coordinate| {far:.3g} m", time.time() - t


async def half_close(port):
    t = time.time()
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.write(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    await w.drain()
    payload = request()
    header = bytes([0x82, 0xFF]) + len(payload).to_bytes(8, "big") + b"\0\0\0\0"  # mask of zeros
    w.write(header + payload)
    await w.drain()
    w.write_eof()
    data = b""
    try:
        while True:
            chunk = await asyncio.wait_for(r.read(1 << 16), 15)
            if not chunk:
                break
            data += chunk
    except asyncio.TimeoutError:
        return "no reply, connection still open after 15 s", time.time() - t
    frames = data.split(b"\r\n\r\n", 1)[-1]
    return ("reply frame received" if b"trajectory" in frames else f"closed without a reply ({len(frames)} bytes)"), time.time() - t


async def idle_slots(url, slots):
    # Silent: no keepalive pings either (a ping is traffic, and resets the server's idle timer).
    held = [await websockets.connect(url, open_timeout=10, ping_interval=None) for _ in range(slots)]
    t = time.time()
    while time.time() - t < LIMIT_S:
        try:
            async with websockets.connect(url, open_timeout=5) as ws:
                await ws.recv()
                return f"let in after {time.time() - t:.0f} s", time.time() - t
        except Exception:  # noqa: BLE001 - a 503 while the silent sockets hold every slot
            await asyncio.sleep(1)
    for h in held:
        await h.close()
    return f"still refused (503) after {LIMIT_S} s", time.time() - t


def server_cases(binary):
    port = free_port()
    p = subprocess.Popen([binary, "serve", "--random-init", "debug", "--port", str(port), "--max-clients", "4"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        p.stdout.readline()
        url = f"ws://127.0.0.1:{port}"
        before = rss_mb(p.pid)
        nils = b"\xdd" + (1 << 22).to_bytes(4, "big") + b"\xc0" * (1 << 22)
        got, secs = asyncio.run(ask(url, nils))
        yield "server: 4 Mi msgpack nils (server RSS before → after)", (
            f"{got[:70]} (RSS {before:.0f} → {rss_mb(p.pid):.0f} MB)", secs, "")
        yield "server: speed 1e20 m/s", (*asyncio.run(ask(url, request(speed=1e20))), "")
        yield "server: speed −50 m/s", (*asyncio.run(ask(url, request(speed=-50.0))), "")
        yield "server: image shape 2³²×2³²×3", (*asyncio.run(ask(url, request(shape=[1 << 32, 1 << 32, 3]))), "")
        yield "server: half-closed socket after a request", (*asyncio.run(half_close(port)), "")
        yield "server: 4 silent clients hold all 4 slots (default idle timeout)", (*asyncio.run(idle_slots(url, 4)), "")
        yield "server: a good request afterwards", (*asyncio.run(ask(url, request())), "")
    finally:
        p.terminate()
        err = p.communicate(timeout=10)[1]
    yield "server: stderr lines mentioning a panic or backtrace", (
        str(sum(("panicked" in l or "backtrace" in l) for l in err.splitlines())), 0.0, "")


def main():
    out, binaries = sys.argv[1], [a.split("=", 1) for a in sys.argv[2:]]
    results = {}
    for name, binary in binaries:
        with tempfile.TemporaryDirectory() as tmp:
            for case, r in [*cli_cases(binary, tmp), *server_cases(binary)]:
                results.setdefault(case, {})[name] = r
                print(f"{name}: {case}: {r}", file=sys.stderr)
    with open(out, "w") as f:
        names = [n for n, _ in binaries]
        f.write("| case | " + " | ".join(f"{n}: exit / s / message" for n in names) + " |\n")
        f.write("|---|" + "---|" * len(names) + "\n")
        for case, by in results.items():
            cells = []
            for n in names:
                code, secs, msg = by.get(n, ("", 0, ""))
                cells.append(f"{code} / {secs:.1f} / {msg}".replace("|", "/"))
            f.write(f"| {case} | " + " | ".join(cells) + " |\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
