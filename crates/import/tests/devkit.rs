//! Cross-check with NVIDIA's devkit (PyPI `physical-ai-av`, installed by .ci/run): the fixture
//! read through the devkit's egomotion interpolator gives the same poses at our sample times,
//! and its video reader picks the same frame at each t0.
//!
//! The interpreter is `$PIDRIVE_PYTHON` (default `python3`). Where the devkit is not importable
//! the test says so and passes, unless `CI` is set or `PIDRIVE_REQUIRE_DEVKIT=1` (both set by
//! .ci/run), where that is a failure. It decodes video: it needs the `ffmpeg` feature.

mod common;
use common::*;
use pidrive_core::kinematics::{HISTORY, HORIZON};
use pidrive_import::clip::{GRID_US, SampleConfig, choose_t0s, poses_at};
use pidrive_import::egomotion::{EgoInterpolator, Egomotion, Pose3, PositionInterpolation, Quat};
use pidrive_import::pipeline::read_zip_member;
use pidrive_import::table::Table;
use pidrive_import::video::{VideoSource, decode_frames, frame_at_or_before};
use std::io::Write;
use std::process::Command;

fn python() -> String {
    std::env::var("PIDRIVE_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn devkit_available() -> bool {
    let ok = Command::new(python())
        .args(["-c", "import physical_ai_av, scipy.spatial.transform as t; t.RigidTransform"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        let msg = format!(
            "the physical-ai-av devkit is not importable by `{}` (HINT: `pip install physical-ai-av`, or set \
             PIDRIVE_PYTHON to an interpreter that has it)",
            python()
        );
        if std::env::var("PIDRIVE_REQUIRE_DEVKIT").is_ok_and(|v| v == "1") || std::env::var_os("CI").is_some() {
            panic!("{msg}; CI and PIDRIVE_REQUIRE_DEVKIT=1 require the cross-check");
        }
        // Written to the stream itself, not through `eprintln!`, which the test harness captures.
        let _ = writeln!(std::io::stderr(), "skipped: the devkit cross-check: {msg}; or run .ci/run");
    }
    ok
}

#[test]
fn devkit_interpolator_gives_our_poses_and_its_reader_our_frames() {
    if !devkit_available() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pai");
    build(&root);
    let clip = GOOD[0];

    // Our side: the egomotion through our readers and interpolator, at our sample times.
    let zip = root.join("labels/egomotion/egomotion.chunk_0000.zip");
    let member = format!("{clip}.egomotion.parquet");
    let table = Table::from_bytes("ego", read_zip_member(&zip, &member).unwrap().into()).unwrap();
    let ego = Egomotion::from_table(&table).unwrap();
    let interp = EgoInterpolator::new(&ego, PositionInterpolation::CubicSpline);
    let cfg = SampleConfig { t0_stride_s: 0.7, ..SampleConfig::default() };
    let ts = frame_timestamps();
    let t0s = choose_t0s(ego.time_range_us(), ts[0], &cfg);
    assert_eq!(t0s.len(), 3);
    let mut times: Vec<i64> = Vec::new();
    for &t0 in &t0s {
        times.extend((1 - HISTORY as i64..=HORIZON as i64).map(|k| t0 + k * GRID_US));
    }
    // Off-grid times too: between egomotion rows, and the very ends of the range.
    let (lo, hi) = ego.time_range_us();
    times.extend([lo, lo + 3_333, 4_321_987, hi - 1, hi]);

    let out = tmp.path().join("devkit.json");
    let join = |v: &[i64]| v.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(",");
    let run = Command::new(python())
        .arg(std::path::Path::new(&manifest_dir()).join("../../scripts/devkit_crosscheck.py"))
        .arg("--root")
        .arg(&root)
        .args(["--clip", clip, "--times-us", &join(&times), "--t0-us", &join(&t0s), "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "devkit script failed:\n{}", String::from_utf8_lossy(&run.stderr));
    let kit: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let poses = kit["poses"].as_array().unwrap();
    assert_eq!(poses.len(), times.len());
    let f = |v: &serde_json::Value| v.as_f64().unwrap();

    // Raw anchor-frame poses: the same spline and slerp, to float precision.
    let mut kit_pose = std::collections::HashMap::new();
    let (mut worst_m, mut worst_q): (f64, f64) = (0.0, 0.0);
    for (p, &t) in poses.iter().zip(&times) {
        assert_eq!(p["t_us"].as_i64().unwrap(), t);
        let tr: Vec<f64> = p["translation"].as_array().unwrap().iter().map(f).collect();
        let q: Vec<f64> = p["quat_xyzw"].as_array().unwrap().iter().map(f).collect();
        let kp = Pose3 { rotation: Quat { x: q[0], y: q[1], z: q[2], w: q[3] }, translation: [tr[0], tr[1], tr[2]] };
        let ours = interp.pose(t).unwrap();
        let d = (0..3).map(|k| (ours.translation[k] - kp.translation[k]).powi(2)).sum::<f64>().sqrt();
        let (a, b) = (ours.rotation, kp.rotation);
        let dot = (a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w).abs();
        worst_m = worst_m.max(d);
        worst_q = worst_q.max(1.0 - dot.min(1.0));
        kit_pose.insert(t, kp);
    }
    assert!(worst_m < 1e-6, "translation differs from the devkit's by {worst_m} m");
    assert!(worst_q < 1e-12, "rotation differs from the devkit's (1 − |q·q'| = {worst_q})");

    // The samples' t0-frame poses, built from the devkit's poses, equal ours.
    for &t0 in &t0s {
        let (history, future) = poses_at(&interp, t0).unwrap();
        let origin = kit_pose[&t0];
        for (k, ours) in (1 - HISTORY as i64..=HORIZON as i64).zip(history.iter().chain(&future)) {
            let theirs = origin.relative_2d(&kit_pose[&(t0 + k * GRID_US)]);
            assert!(ours.position().dist(theirs.position()) < 1e-6, "t0 {t0} k {k}: {ours:?} vs {theirs:?}");
            assert!((ours.heading - theirs.heading).abs() < 1e-9);
        }
    }

    // The frame at t0: same index, same picture.
    let video = VideoSource::from_zip(
        &root.join(format!("camera/{CAMERA}/{CAMERA}.chunk_0000.zip")),
        &format!("{clip}.{CAMERA}.mp4"),
        tmp.path(),
    )
    .unwrap();
    let indices: Vec<usize> = t0s.iter().map(|&t| frame_at_or_before(&ts, t).unwrap()).collect();
    let (images, _) = decode_frames(&video, &indices, 0, 1).unwrap();
    for ((frame, img), &idx) in kit["frames"].as_array().unwrap().iter().zip(&images).zip(&indices) {
        assert_eq!(frame["frame_index"].as_u64().unwrap() as usize, idx, "{frame}");
        assert_eq!(frame["frame_timestamp_us"].as_i64().unwrap(), ts[idx]);
        let rgb: Vec<i32> =
            frame["centre_rgb"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap() as i32).collect();
        let ours = img.pixel(img.width / 2, img.height / 2);
        for k in 0..3 {
            assert!((rgb[k] - ours[k] as i32).abs() <= 2, "frame {idx}: devkit {rgb:?}, ours {ours:?}");
        }
    }
    eprintln!(
        "devkit {} agrees: {} poses (worst {worst_m:.2e} m), {} frames",
        kit["devkit_version"],
        times.len(),
        indices.len()
    );
}

/// This crate's directory, read when the test runs (cargo sets it for `cargo test`), not baked
/// in at compile time: a build cache shared between checkouts at other paths keeps test
/// binaries whose compile-time path points into another checkout.
fn manifest_dir() -> String {
    std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())
}
