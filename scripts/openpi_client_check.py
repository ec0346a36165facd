"""Drives a running `pidrive serve` with the unmodified PyPI openpi-client (DESIGN.md §8).

Usage: python3 scripts/openpi_client_check.py HOST PORT API_KEY [N]
Checks: the metadata, N inferences (default 100) with the right shapes and finite values,
error frames for bad requests followed by good requests that succeed, an oversized message,
noise-seed determinism, concurrent clients, and that a wrong or missing API key is refused.
Exits non-zero on the first failure; the last line is "N passed, 0 failed".
"""

import sys
import threading

import numpy as np
import websockets.exceptions
from openpi_client import websocket_client_policy

host, port, key = sys.argv[1], int(sys.argv[2]), sys.argv[3]
n_infer = int(sys.argv[4]) if len(sys.argv) > 4 else 100
passed = 0


def check(name, cond, detail=""):
    global passed
    if not cond:
        print(f"FAIL {name}: {detail}", flush=True)
        sys.exit(1)
    passed += 1
    print(f"ok   {name}", flush=True)


def client(api_key=key):
    return websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)


def obs(rng, h=480, w=640, prompt="follow lane", **extra):
    o = {
        "observation/image": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        "observation/state": np.array([8.0, 0.2, 0.001, 0.01], dtype=np.float32),
        "prompt": prompt,
    }
    o.update(extra)
    return o


def expect_error(policy, o, needle, name):
    try:
        policy.infer(o)
    except RuntimeError as e:
        check(name, needle in str(e), f"error text lacks {needle!r}: {e}")
        return
    check(name, False, "no error frame")


def good(policy, reply, horizon):
    a, t = reply["actions"], reply["trajectory"]
    return (
        a.shape == (horizon, 2)
        and t.shape == (horizon, 3)
        and a.dtype == np.float32
        and np.isfinite(a).all()
        and np.isfinite(t).all()
        and reply["server_timing"]["infer_ms"] > 0
    )


rng = np.random.default_rng(0)
policy = client()
meta = policy.get_server_metadata()
for k in ["preset", "action_space", "dt_s", "horizon", "commands", "state_fields", "norm_stats_id", "image_size", "noise_scale"]:
    check(f"metadata has {k}", k in meta, str(meta))
horizon = meta["horizon"]
check("metadata values", horizon == 64 and meta["dt_s"] == 0.1 and "turn left" in meta["commands"], str(meta))
check("metadata noise_scale is the default 1", meta["noise_scale"] == 1.0, str(meta))
check("state fields", meta["state_fields"] == ["speed_mps", "accel_mps2", "curvature_per_m", "yaw_rate_radps"])

commands = meta["commands"]
sizes = [(480, 640), (64, 64), (224, 224), (90, 160)]
ok = 0
for i in range(n_infer):
    h, w = sizes[i % len(sizes)]
    reply = policy.infer(obs(rng, h, w, prompt=commands[i % len(commands)]))
    ok += good(policy, reply, horizon)
check(f"{n_infer} inferences with shapes ({horizon},2)/({horizon},3) and finite values", ok == n_infer, f"{ok} good")

# Bad requests: an error frame each, and the same connection then serves a good request.
bad = obs(rng)
bad["observation/image"] = bad["observation/image"].astype(np.float32)
expect_error(policy, bad, "uint8", "wrong image dtype is an error frame")
check("good request after a bad one", good(policy, policy.infer(obs(rng)), horizon))
bad = obs(rng)
bad["observation/image"] = np.zeros((64, 64), dtype=np.uint8)
expect_error(policy, bad, "H×W×3", "wrong image shape is an error frame")
bad = obs(rng)
bad["observation/state"] = np.array([1.0, np.nan, 0.0, 0.0], dtype=np.float32)
expect_error(policy, bad, "not finite", "NaN state is an error frame")
bad = obs(rng)
bad["observation/state"] = np.zeros(3, dtype=np.float32)
expect_error(policy, bad, "shape", "wrong state shape is an error frame")
expect_error(policy, obs(rng, prompt="do a barrel roll"), "expected one of", "unknown command is an error frame")
expect_error(policy, {"prompt": "drive"}, "missing key", "missing image is an error frame")
check("good request after the bad ones", good(policy, policy.infer(obs(rng)), horizon))

# Determinism: the same noise seed gives the same chunk.
o = obs(rng, noise_seed=1234)
a, b = policy.infer(o), policy.infer(o)
check("same noise_seed, same actions", np.array_equal(a["actions"], b["actions"]) and a["noise_seed"] == 1234)

# Oversized: an error frame and a close; the server stays up for a new client.
big = client()
try:
    big.infer(obs(rng, 4000, 4000))  # 48 MB > the server's 32 MiB default
    check("oversized message refused", False, "accepted")
except RuntimeError as e:
    check("oversized message is an error frame", "too large" in str(e), str(e))
check("new client after an oversized message", good(policy, client().infer(obs(rng)), horizon))

# Concurrency: 4 clients at once, each its own connection.
results = []


def worker(seed):
    p, r = client(), np.random.default_rng(seed)
    results.extend(good(p, p.infer(obs(r, 120, 160)), horizon) for _ in range(5))


threads = [threading.Thread(target=worker, args=(s,)) for s in range(4)]
for t in threads:
    t.start()
for t in threads:
    t.join()
check("4 concurrent clients, 20 good replies", results.count(True) == 20, str(results))

# API key: wrong and missing keys are refused at the handshake (HTTP 401).
for name, bad_key in [("wrong", key + "x"), ("missing", None)]:
    try:
        client(api_key=bad_key)
        check(f"{name} API key refused", False, "connected")
    except websockets.exceptions.InvalidStatus as e:
        check(f"{name} API key refused", e.response.status_code == 401, str(e))

print(f"{passed} passed, 0 failed")
