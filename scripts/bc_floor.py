#!/usr/bin/env python3
"""What the ego state and the command alone predict: a ridge regression floor for BC.

Fits one linear map from [state, state², command one-hot, command × state] to the 64 × 2 action
chunk on the train split, integrates it with the unicycle model of DESIGN.md §1 and reports ADE on the
test split beside constant velocity. With --scenario the scenario label (what a perfect scene
classifier would know from the camera) is added. A deterministic regressor gives the conditional
mean; a generative policy evaluated on one sample pays for its spread on top (see --trajectories).

    python3 scripts/bc_floor.py DATA_DIR [--split val|test] [--scenario] [--scene-labels]
        # --scene-labels adds what a perfect front camera would read: the seven labels of
        # `pidrive train vision` (lane offsets 10-60 m ahead, lead present / distance)
    python3 scripts/bc_floor.py DATA_DIR --trajectories EVAL_DIR... --model bc
        # one `pidrive eval --save-trajectories --seed S` folder per seed: single-sample ADE,
        # the ADE of the mean path over the seeds, and the spread of the draws around it

Needs pandas and pyarrow.
"""
import argparse
import glob
import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

COLS = ["scene_json", "clip_id", "scenario", "command", "future_x", "future_y", "action_accel", "action_curvature",
        "v0_mps", "ego_speed_mps", "ego_accel_mps2", "ego_curvature_per_m", "ego_yaw_rate_radps"]


def load(data, split):
    files = sorted(glob.glob(f"{data}/{split}/*.parquet"))
    if not files:
        raise SystemExit(f"no shards in {data}/{split}")
    return pd.concat([pq.read_table(f, columns=COLS).to_pandas() for f in files], ignore_index=True)


def project(pts, p):
    """Arc length of the foot of p on the polyline pts and the signed lateral offset (left +)."""
    best, s0 = (np.inf, 0.0, 0.0), 0.0
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        seg = b - a
        length = np.linalg.norm(seg)
        if length < 1e-12:
            continue
        u = seg / length
        t = np.dot(p - a, u)
        t = np.clip(t, -np.inf if i == 0 else 0.0, np.inf if i == len(pts) - 2 else length)
        foot = a + u * t
        dist = np.linalg.norm(p - foot)
        if dist < best[0]:
            best = (dist, s0 + t, u[0] * (p - a)[1] - u[1] * (p - a)[0])
        s0 += length
    return best[1], best[2]


def point_at(pts, s):
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return np.interp(s, cum, pts[:, 1])


def scene_labels(scene_json):
    """The labels of crates/train/src/scene.rs `scene_labels`, lane offsets kept everywhere (the ridge needs
    every value; the Rust labels leave them out where the ego is not driving along the lane)."""
    j = json.loads(scene_json)
    lane = j.get("lane_reference") or j["route"]
    pts = np.array([[q["x"], q["y"]] for q in lane["points"]])
    s0 = project(pts, np.zeros(2))[0]
    out = [point_at(pts, s0 + a) for a in (10, 20, 30, 40, 60)]
    lead = None
    for a in j["agents"]:
        s, d = project(pts, np.array([a["poses"][0]["x"], a["poses"][0]["y"]]))
        if 0 < s - s0 <= 80 and abs(d) < 2.0:
            lead = s - s0 if lead is None else min(lead, s - s0)
    return out + [float(lead is not None), 80.0 if lead is None else lead]


def features(d, commands, scenarios, scene=False):
    x = np.stack([d.ego_speed_mps, d.ego_accel_mps2, d.ego_curvature_per_m * 100, d.ego_yaw_rate_radps * 10,
                  d.v0_mps], 1)
    onehot = lambda col, values: np.stack([(col == v).values for v in values], 1).astype(float)
    cmd = onehot(d.command, commands)
    parts = [x, x ** 2, cmd, np.ones((len(d), 1)), (cmd[:, :, None] * x[:, None, :]).reshape(len(d), -1)]
    if scenarios:
        scn = onehot(d.scenario, scenarios)
        parts += [scn, (scn[:, :, None] * x[:, None, :]).reshape(len(d), -1),
                  (scn[:, :, None] * cmd[:, None, :]).reshape(len(d), -1)]
    if scene:
        f = np.array([scene_labels(j) for j in d.scene_json])
        f[:, 6] /= 10
        parts += [f, f ** 2, (f[:, :, None] * x[:, None, :]).reshape(len(d), -1)]
    return np.concatenate(parts, 1)


def integrate(v0, a, k, dt=0.1):
    """DESIGN.md §1's forward model (exact heading for constant a, κ; trapezoid positions)."""
    v, th, x, y, out = v0, 0.0, 0.0, 0.0, []
    for ai, ki in zip(a, k):
        v1 = v + dt * ai
        th1 = th + dt * ki * v + 0.5 * dt * dt * ki * ai
        x += 0.5 * dt * (v * np.cos(th) + v1 * np.cos(th1))
        y += 0.5 * dt * (v * np.sin(th) + v1 * np.sin(th1))
        v, th = v1, th1
        out.append((x, y))
    return np.array(out)


def gt(row):
    return np.stack([row.future_x, row.future_y], 1)


def ade(p, g):
    return float(np.linalg.norm(p - g, axis=1).mean())


def floor(args):
    train, test = load(args.data, "train"), load(args.data, args.split)
    commands = sorted(train.command.unique())
    scenarios = sorted(train.scenario.unique()) if args.scenario else None
    xtr = features(train, commands, scenarios, args.scene_labels)
    xte = features(test, commands, scenarios, args.scene_labels)
    y = np.concatenate([np.stack(train.action_accel.values), np.stack(train.action_curvature.values)], 1)
    w = np.linalg.solve(xtr.T @ xtr + (1e-2 if args.scene_labels else 1e-3) * np.eye(xtr.shape[1]), xtr.T @ y)
    pred = xte @ w
    h = pred.shape[1] // 2
    rows = []
    for i, r in test.iterrows():
        rows.append(dict(scenario=r.scenario,
                         ridge=ade(integrate(r.v0_mps, pred[i, :h], pred[i, h:]), gt(r)),
                         constant_velocity=ade(integrate(r.v0_mps, np.zeros(h), np.zeros(h)), gt(r))))
    d = pd.DataFrame(rows)
    label = "state + command" + (" + scenario" if args.scenario else "") + (" + scene labels" if args.scene_labels else "")
    print(f"ridge on {label}: {args.split} ADE mean {d.ridge.mean():.2f} m, median {d.ridge.median():.2f} m; "
          f"constant velocity {d.constant_velocity.mean():.2f} m ({len(d)} clips)")
    print(d.groupby("scenario")[["ridge", "constant_velocity"]].mean().round(2).to_string())


def spread(args):
    test = load(args.data, args.split).set_index("clip_id")
    paths = {}
    for folder in args.trajectories:
        for line in open(f"{folder}/trajectories.jsonl"):
            r = json.loads(line)
            if r["model"] == args.model:
                paths.setdefault(r["clip_id"], []).append(np.stack([r["x"], r["y"]], 1))
    rows = []
    for clip, draws in paths.items():
        g, mean = gt(test.loc[clip]), np.mean(draws, 0)
        rows.append(dict(scenario=test.loc[clip].scenario,
                         single=np.mean([ade(p, g) for p in draws]),
                         mean_path=ade(mean, g),
                         spread=np.mean([ade(p, mean) for p in draws])))
    d = pd.DataFrame(rows)
    n = min(len(v) for v in paths.values())
    print(f"{args.model}, {n} draws per clip, {len(d)} clips: single-sample ADE {d.single.mean():.2f} m, "
          f"ADE of the mean path {d.mean_path.mean():.2f} m, spread of the draws {d.spread.mean():.2f} m")
    print(d.groupby("scenario")[["single", "mean_path", "spread"]].mean().round(2).to_string())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--split", default="val", help="the split evaluated (val for development, test for a final report)")
    ap.add_argument("--scenario", action="store_true")
    ap.add_argument("--scene-labels", action="store_true")
    ap.add_argument("--trajectories", nargs="+")
    ap.add_argument("--model", default="bc")
    a = ap.parse_args()
    spread(a) if a.trajectories else floor(a)
