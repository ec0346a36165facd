#!/usr/bin/env python3
"""Reads a local PhysicalAI-AV folder through NVIDIA's `physical-ai-av` devkit, offline, and
writes what it sees as JSON: egomotion poses from the devkit's interpolator at the given times,
and the frame its `SeekVideoReader` picks at each t0 (index, timestamp, centre pixel).

The devkit reads through a Hugging Face hub cache, not a plain folder; this script makes a
temporary one whose snapshot links to the folder (DESIGN.md §9) and runs with HF_HUB_OFFLINE=1.
`crates/import/tests/devkit.rs` compares the output with pidrive's importer.

usage: devkit_crosscheck.py --root DIR --clip ID --times-us T,T,… --t0-us T,… --out OUT.json
"""
import argparse
import json
import os
import pathlib
import tempfile

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported

import numpy as np  # noqa: E402
import physical_ai_av  # noqa: E402

REVISION = "0123456789abcdef0123456789abcdef01234567"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--clip", required=True)
    ap.add_argument("--camera", default="camera_front_wide_120fov")
    ap.add_argument("--times-us", required=True)
    ap.add_argument("--t0-us", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    times = np.array([int(t) for t in a.times_us.split(",")], dtype=np.int64)
    t0s = np.array([int(t) for t in a.t0_us.split(",")], dtype=np.int64)

    with tempfile.TemporaryDirectory() as cache:
        repo = pathlib.Path(cache) / "datasets--nvidia--PhysicalAI-Autonomous-Vehicles"
        (repo / "snapshots").mkdir(parents=True)
        (repo / "refs").mkdir()
        (repo / "refs" / "main").write_text(REVISION)
        os.symlink(pathlib.Path(a.root).resolve(), repo / "snapshots" / REVISION)
        ds = physical_ai_av.PhysicalAIAVDatasetInterface(revision=REVISION, cache_dir=cache)

        interp = ds.get_clip_feature(a.clip, "egomotion")
        state = interp(times)
        translation = state.pose.translation
        quat = state.pose.rotation.as_quat()  # x y z w

        reader = ds.get_clip_feature(a.clip, a.camera)
        images, frame_ts = reader.decode_images_from_timestamps(t0s)
        frame_idx = reader._get_frame_idxs_from_timestamps(t0s)
        frames = []
        for t0, img, ts, idx in zip(t0s, images, frame_ts, frame_idx):
            h, w = img.shape[:2]
            frames.append(
                {
                    "t0_us": int(t0),
                    "frame_index": int(idx),
                    "frame_timestamp_us": int(ts),
                    "centre_rgb": [int(v) for v in img[h // 2, w // 2]],
                    "width": int(w),
                    "height": int(h),
                }
            )
        reader.close()

    out = {
        "devkit_version": physical_ai_av.__version__,
        "poses": [
            {"t_us": int(t), "translation": [float(v) for v in tr], "quat_xyzw": [float(v) for v in q]}
            for t, tr, q in zip(times, translation, quat)
        ],
        "frames": frames,
    }
    pathlib.Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
