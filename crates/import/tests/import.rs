//! The importer on a fixture in the real layout (see `common`): the imported future equals the
//! analytic path within 1 cm, the stored image is the frame at or before t0, failures and
//! absent chunks are counted, and a re-run resumes without redoing a shard.

mod common;
use common::*;
use pidrive_core::geometry::Vec2;
use pidrive_core::scene::DrivableArea;
use pidrive_data::SplitReader;
use pidrive_import::clip::SampleConfig;
use pidrive_import::video::frame_at_or_before;
use pidrive_import::{ImportOptions, LabelPipeline, import};

fn decode_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let mut r = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn options(root: &std::path::Path, out: &std::path::Path) -> ImportOptions {
    let mut o = ImportOptions::new(root, out);
    o.threads = 2;
    o.clips_per_shard = 1;
    o.sample = SampleConfig { t0_stride_s: 0.7, image_width: 80, ..SampleConfig::default() };
    o
}

#[test]
fn imported_future_is_the_analytic_path_and_the_image_is_the_frame_at_t0() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pai");
    build(&root);
    let out = tmp.path().join("shards");
    let opts = options(&root, &out);
    let bar = indicatif::ProgressBar::hidden();
    let s = import(&opts, &LabelPipeline::geometric(), &bar).unwrap();

    // What happened to every clip is accounted for.
    assert_eq!(s.clips_in_index, 5);
    assert_eq!(s.clips_without_local_chunks, 1, "{s:?}");
    assert!(s.missing_chunk_files.iter().any(|f| f.ends_with("camera_front_wide_120fov.chunk_0001.zip")));
    assert_eq!((s.clips_planned, s.clips_imported, s.clips_failed), (4, 2, 2), "{s:?}");
    assert_eq!(s.failures_by_stage.get("egomotion"), Some(&1));
    assert_eq!(s.failures_by_stage.get("video"), Some(&1));
    let failures = std::fs::read_to_string(out.join("failures.jsonl")).unwrap();
    assert!(failures.contains(CORRUPT) && failures.contains("egomotion.chunk_0000.zip!"), "{failures}");
    assert!(failures.contains("not a readable parquet file"), "{failures}");
    assert!(failures.contains(&format!("{BAD_VIDEO}.camera_front_wide_120fov.mp4")), "{failures}");
    // Egomotion −0.05 … 9.5 s: t0 from 1.6 s to 3.1 s every 0.7 s → 1.6, 2.3, 3.0.
    assert_eq!(s.samples, 6, "{s:?}");
    assert_eq!(s.clips_with_intrinsics, 1);
    assert_eq!(s.command_sources.get("geometric"), Some(&6));

    let ts = frame_timestamps();
    let mut seen = 0;
    for split in ["train", "val"] {
        let reader = SplitReader::open(&out, split).unwrap();
        for sample in reader.iter() {
            let sample = sample.unwrap();
            seen += 1;
            assert_eq!(sample.source, "physical_ai_av");
            let (clip, t0) = sample.clip_id.split_once('@').unwrap();
            let t0_us: i64 = t0.parse().unwrap();
            let t0_s = t0_us as f64 / 1e6;
            // Future and history against the closed form, within 1 cm (and 1 mrad).
            let mut worst: f64 = 0.0;
            for (i, p) in sample.future.iter().enumerate() {
                let want = analytic_relative(t0_s, t0_s + (i + 1) as f64 * 0.1);
                worst = worst.max(p.position().dist(want.position()));
                assert!((p.heading - want.heading).abs() < 1e-3, "heading {i}: {p:?} vs {want:?}");
            }
            for (i, p) in sample.history.iter().enumerate() {
                let want = analytic_relative(t0_s, t0_s - (15 - i) as f64 * 0.1);
                worst = worst.max(p.position().dist(want.position()));
            }
            assert!(worst < 0.01, "{}: worst pose error {worst} m", sample.clip_id);
            let last = sample.history.last().unwrap();
            assert_eq!((last.x, last.y, last.heading), (0.0, 0.0, 0.0));
            // The speed and the fit: v0 from the history, the chunk reproduces the future.
            assert!((sample.v0_mps - (V0 + A * t0_s)).abs() < 0.05, "v0 {}", sample.v0_mps);
            let back = pidrive_core::kinematics::action_to_traj(&sample.actions, sample.v0_mps, 0.1);
            assert!(pidrive_core::metrics::ade(&back, &sample.future) < 0.05);
            // The image: 80 px wide, and the frame at or before t0.
            let (w, h, rgb) = decode_png(&sample.image_png);
            assert_eq!((w, h), (80, 48));
            assert_eq!((sample.camera.width, sample.camera.height), (80, 48));
            let centre = ((h / 2 * w + w / 2) * 3) as usize;
            let got = nearest_frame([rgb[centre], rgb[centre + 1], rgb[centre + 2]], ts.len());
            let want = frame_at_or_before(&ts, t0_us).unwrap();
            assert_eq!(got, want, "{}: decoded frame {got}, frame at t0 is {want}", sample.clip_id);
            let c = frame_colour(want);
            for k in 0..3 {
                assert!(
                    (rgb[centre + k] as i32 - c[k] as i32).abs() <= 6,
                    "colour {:?} vs {c:?}",
                    &rgb[centre..centre + 3]
                );
            }
            // Intrinsics: read for the first clip (scaled by 80/160), defaults for the other.
            if clip == GOOD[0] {
                assert!((sample.camera.fx_px - FW_POLY_1 * 0.5).abs() < 1e-9);
                assert!((sample.camera.cx_px - CX * 0.5).abs() < 1e-9 && (sample.camera.cy_px - CY * 0.5).abs() < 1e-9);
            } else {
                let f = 80.0 / 2.0 / 60f64.to_radians();
                assert!((sample.camera.fx_px - f).abs() < 1e-9, "{:?}", sample.camera);
            }
            // The corridor is the realised path, and says so.
            assert!(sample.scene.drivable_area.is_derived_from_ground_truth());
            assert!(matches!(sample.scene.drivable_area, DrivableArea::Corridor { .. }));
            assert!(sample.future.iter().all(|p| sample.scene.drivable_area.contains(p.position())));
            assert!(!sample.scene.drivable_area.contains(Vec2::new(10.0, -8.0)));
            // Constant-radius arc, R = 60 m: a bend, so `follow lane` by the geometric rule.
            assert_eq!(sample.command.as_str(), "follow lane");
            assert_eq!(sample.command_source, "geometric");
            assert!(sample.ego_state.curvature_per_m > 0.0);
        }
    }
    assert_eq!(seen, 6);

    // Resume: every unit is finished, so nothing is redone and the shards are untouched.
    let shard = out.join("train/shard-00000.parquet");
    let before = std::fs::metadata(&shard).unwrap().modified().unwrap();
    let again = import(&opts, &LabelPipeline::geometric(), &bar).unwrap();
    assert_eq!((again.units_run, again.units_resumed), (0, 4));
    assert_eq!((again.samples, again.clips_failed), (6, 2));
    assert_eq!(std::fs::metadata(&shard).unwrap().modified().unwrap(), before);

    // A killed import: drop one unit's marker (and shard); only that unit is redone.
    std::fs::remove_file(out.join("val/shard-00000.done.json")).unwrap();
    std::fs::remove_file(out.join("val/shard-00000.parquet")).unwrap();
    let resumed = import(&opts, &LabelPipeline::geometric(), &bar).unwrap();
    assert_eq!((resumed.units_run, resumed.units_resumed, resumed.samples), (1, 3, 6));

    // Other options into the same directory are refused.
    let mut other = options(&root, &out);
    other.sample.t0_stride_s = 1.0;
    let err = import(&other, &LabelPipeline::geometric(), &bar).unwrap_err().to_string();
    assert!(err.contains("other options"), "{err}");
}

#[test]
fn full_frames_and_linear_positions() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pai");
    build(&root);
    let out = tmp.path().join("shards");
    let mut opts = options(&root, &out);
    opts.splits = vec!["val".into()];
    opts.sample.image_width = 0;
    opts.sample.max_t0_per_clip = 1;
    // t0 = 3.1 s: frame 92, beyond the decoder's read-ahead, so the decoder seeks (key frames
    // every 12, B-frames).
    opts.sample.t0_first_s = Some(3.05);
    opts.sample.positions = pidrive_import::egomotion::PositionInterpolation::Linear;
    let s = import(&opts, &LabelPipeline::geometric(), &indicatif::ProgressBar::hidden()).unwrap();
    assert_eq!((s.clips_other_splits, s.samples), (4, 1), "{s:?}");
    let sample = SplitReader::open(&out, "val").unwrap().get(0).unwrap();
    let (w, h, rgb) = decode_png(&sample.image_png);
    assert_eq!((w, h), (WIDTH, HEIGHT));
    assert!(sample.clip_id.ends_with("@3100000"), "{}", sample.clip_id);
    let centre = ((h / 2 * w + w / 2) * 3) as usize;
    let want = frame_at_or_before(&frame_timestamps(), 3_100_000).unwrap();
    assert_eq!(want, 92);
    assert_eq!(nearest_frame([rgb[centre], rgb[centre + 1], rgb[centre + 2]], frame_timestamps().len()), want);
    // Linear interpolation of 100 Hz samples of a 60 m arc: chord error ≤ v²Δt²/(8R) ≈ 0.01 mm.
    let t0_s = sample.clip_id.split_once('@').unwrap().1.parse::<f64>().unwrap() / 1e6;
    for (i, p) in sample.future.iter().enumerate() {
        assert!(p.position().dist(analytic_relative(t0_s, t0_s + (i + 1) as f64 * 0.1).position()) < 0.01);
    }
}
