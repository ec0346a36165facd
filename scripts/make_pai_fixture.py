#!/usr/bin/env python3
"""Writes a synthetic PhysicalAI-AV copy of realistic size in the dataset's layout, with pandas
and pyarrow as the real files are written: for the import benchmark (scripts/bench-import.sh).

Per clip: 20 s of 100 Hz egomotion (an arc of a per-clip radius, accelerating) in
labels/egomotion/egomotion.chunk_NNNN.zip, and a 1080p 30 fps H.264 mp4 (ffmpeg's testsrc2,
encoded once and shared by every clip) with its timestamps and blurred-boxes parquet in
camera/camera_front_wide_120fov/camera_front_wide_120fov.chunk_NNNN.zip; zips stored
uncompressed as the dataset's.

usage: make_pai_fixture.py --out DIR [--clips 16] [--clips-per-chunk 8] [--seconds 20] [--size 1920x1080]
"""
import argparse
import io
import json
import pathlib
import subprocess
import tempfile
import uuid
import zipfile

import numpy as np
import pandas as pd

CAM = "camera_front_wide_120fov"


def parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf)
    return buf.getvalue()


def egomotion(seconds: float, radius: float) -> pd.DataFrame:
    t = np.arange(-50_000, int(seconds * 1e6) + 1, 10_000, dtype=np.int64)
    ts = t / 1e6
    v0, a = 8.0, 0.3
    s = v0 * ts + 0.5 * a * ts**2
    th = s / radius
    x, y = radius * np.sin(th), radius * (1 - np.cos(th))
    v = v0 + a * ts
    z = np.zeros_like(ts)
    return pd.DataFrame(
        {
            "timestamp": t,
            "qx": z, "qy": z, "qz": np.sin(th / 2), "qw": np.cos(th / 2),
            "x": x, "y": y, "z": z,
            "vx": v * np.cos(th), "vy": v * np.sin(th), "vz": z,
            "ax": a * np.cos(th) - v**2 / radius * np.sin(th), "ay": a * np.sin(th) + v**2 / radius * np.cos(th),
            "az": z,
            "curvature": np.full_like(ts, 1 / radius),
        }
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--clips-per-chunk", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--size", default="1920x1080")
    a = ap.parse_args()
    root = pathlib.Path(a.out)
    (root / "labels/egomotion").mkdir(parents=True, exist_ok=True)
    (root / f"camera/{CAM}").mkdir(parents=True, exist_ok=True)
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    features = pd.DataFrame(
        {
            "feature": [CAM, "egomotion"],
            "directory": ["camera", "labels"],
            "chunk_path": [
                f"camera/{CAM}/{CAM}.chunk_{{chunk_id:04d}}.zip",
                "labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip",
            ],
            "clip_files_in_zip": [
                json.dumps(
                    {
                        "video": f"{{clip_id}}.{CAM}.mp4",
                        "frame_timestamps": f"{{clip_id}}.{CAM}.timestamps.parquet",
                        "blurred_boxes": f"{{clip_id}}.{CAM}.blurred_boxes.parquet",
                    }
                ),
                json.dumps({"egomotion": "{clip_id}.egomotion.parquet"}),
            ],
        }
    )
    features.to_csv(root / "features.csv", index=False)
    rng = np.random.default_rng(0)
    ids = [str(uuid.UUID(int=int(rng.integers(0, 2**62)) << 64 | i, version=4)) for i in range(a.clips)]
    chunks = [i // a.clips_per_chunk for i in range(a.clips)]
    splits = ["train" if i % 10 < 8 else ("val" if i % 10 == 8 else "test") for i in range(a.clips)]
    pd.DataFrame({"chunk": chunks, "split": splits}, index=pd.Index(ids, name="clip_id")).to_parquet(
        root / "clip_index.parquet"
    )
    with tempfile.TemporaryDirectory() as tmp:
        mp4 = pathlib.Path(tmp) / "clip.mp4"
        subprocess.run(
            ["ffmpeg", "-loglevel", "error", "-y", "-f", "lavfi", "-i", f"testsrc2=size={a.size}:rate=30",
             "-t", str(a.seconds), "-c:v", "libx264", "-preset", "veryfast", "-g", "30", "-pix_fmt", "yuv420p",
             str(mp4)],
            check=True,
        )
        video = mp4.read_bytes()
    n_frames = int(a.seconds * 30)
    frame_ts = pd.DataFrame({"timestamp": (16_000 + np.arange(n_frames) * 1e6 / 30).round().astype(np.int64)})
    boxes = pd.DataFrame({"timestamp": np.array([], dtype=np.int64)})
    for chunk in sorted(set(chunks)):
        members = [(i, c) for i, (c, k) in enumerate(zip(ids, chunks)) if k == chunk]
        with zipfile.ZipFile(root / f"labels/egomotion/egomotion.chunk_{chunk:04d}.zip", "w", zipfile.ZIP_STORED) as z:
            for i, c in members:
                z.writestr(f"{c}.egomotion.parquet", parquet_bytes(egomotion(a.seconds, 40.0 + 30.0 * i)))
        with zipfile.ZipFile(root / f"camera/{CAM}/{CAM}.chunk_{chunk:04d}.zip", "w", zipfile.ZIP_STORED) as z:
            for _, c in members:
                z.writestr(f"{c}.{CAM}.mp4", video)
                z.writestr(f"{c}.{CAM}.timestamps.parquet", parquet_bytes(frame_ts))
                z.writestr(f"{c}.{CAM}.blurred_boxes.parquet", parquet_bytes(boxes))
    print(f"wrote {a.clips} clips in {len(set(chunks))} chunks to {root}")


if __name__ == "__main__":
    main()
