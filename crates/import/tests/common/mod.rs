//! A small PhysicalAI-AV copy in the real layout, built by the tests: `features.csv`,
//! `clip_index.parquet` and the metadata tables with pandas index metadata (as pandas writes
//! them, so the devkit reads them unchanged), egomotion parquet with the exact column names and
//! dtypes inside a stored chunk zip, and per clip an H.264 mp4 encoded with the `ffmpeg` CLI
//! from solid-colour frames that encode their index, beside its frame-timestamp parquet.
//!
//! The ego drives an arc of radius `RADIUS_M` with speed `V0 + A·t`, placed in the anchor frame
//! by a fixed offset and yaw, so every pose has a closed form (`analytic_relative`).
#![allow(dead_code)]

use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use parquet::arrow::ArrowWriter;
use pidrive_core::geometry::Pose2;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;

pub const CAMERA: &str = "camera_front_wide_120fov";
pub const RADIUS_M: f64 = 60.0;
pub const V0: f64 = 7.0;
pub const A: f64 = 0.4;
pub const EGO_START_US: i64 = -50_000;
pub const DURATION_US: i64 = 9_500_000;
pub const FPS: f64 = 30.0;
/// End of exposure of frame k: FRAME_OFFSET_US + k / FPS.
pub const FRAME_OFFSET_US: i64 = 16_000;
pub const WIDTH: u32 = 160;
pub const HEIGHT: u32 = 96;
/// The anchor-frame placement of the arc.
pub const OFFSET: [f64; 3] = [120.0, -35.0, 2.5];
pub const YAW0: f64 = 0.7;

/// Clip ids: two good clips in chunk 0, one with a corrupt egomotion member and one with a
/// corrupt mp4 in chunk 0, one in chunk 1 whose camera zip is absent.
pub const GOOD: [&str; 2] = ["0a0b0c0d-0000-4000-8000-000000000001", "0a0b0c0d-0000-4000-8000-000000000002"];
pub const CORRUPT: &str = "0a0b0c0d-0000-4000-8000-000000000003";
pub const ABSENT: &str = "0a0b0c0d-0000-4000-8000-000000000004";
/// Good egomotion, but its mp4 is truncated garbage.
pub const BAD_VIDEO: &str = "0a0b0c0d-0000-4000-8000-000000000005";

/// Arc length at t (s).
pub fn arc_s(t: f64) -> f64 {
    V0 * t + 0.5 * A * t * t
}

/// Pose at t (s) in the anchor frame: (x, y, z, yaw).
pub fn anchor_pose(t: f64) -> [f64; 4] {
    let th = arc_s(t) / RADIUS_M;
    let (lx, ly) = (RADIUS_M * th.sin(), RADIUS_M * (1.0 - th.cos()));
    let (c, s) = (YAW0.cos(), YAW0.sin());
    [OFFSET[0] + c * lx - s * ly, OFFSET[1] + s * lx + c * ly, OFFSET[2], YAW0 + th]
}

/// The pose at t seen from the pose at t0 (both seconds): closed form on the circle.
pub fn analytic_relative(t0: f64, t: f64) -> Pose2 {
    let d = (arc_s(t) - arc_s(t0)) / RADIUS_M;
    Pose2::new(RADIUS_M * d.sin(), RADIUS_M * (1.0 - d.cos()), d)
}

pub fn frame_timestamps() -> Vec<i64> {
    let n = ((DURATION_US - FRAME_OFFSET_US) as f64 * FPS / 1e6).floor() as usize;
    (0..n).map(|k| FRAME_OFFSET_US + (k as f64 * 1e6 / FPS).round() as i64).collect()
}

/// The solid colour of frame k (distinct for neighbours, away from the clipping range).
pub fn frame_colour(k: usize) -> [u8; 3] {
    [(40 + (k * 53) % 176) as u8, (40 + (k * 97) % 176) as u8, (40 + (k * 29) % 176) as u8]
}

/// The frame whose colour is nearest to `rgb`.
pub fn nearest_frame(rgb: [u8; 3], frames: usize) -> usize {
    (0..frames)
        .min_by_key(|&k| {
            let c = frame_colour(k);
            (0..3).map(|i| (c[i] as i32 - rgb[i] as i32).pow(2)).sum::<i32>()
        })
        .unwrap()
}

/// Parquet bytes; `index` names the column pandas should restore as the index.
pub fn parquet(columns: Vec<(&str, ArrayRef)>, index: Option<&str>) -> Vec<u8> {
    let batch = RecordBatch::try_from_iter(columns.iter().map(|(n, a)| (*n, a.clone()))).unwrap();
    let pandas_type = |a: &ArrayRef| match a.data_type() {
        arrow_schema::DataType::Int64 => ("int64", "int64"),
        arrow_schema::DataType::Float64 => ("float64", "float64"),
        arrow_schema::DataType::Boolean => ("bool", "bool"),
        _ => ("unicode", "object"),
    };
    let mut cols: Vec<serde_json::Value> = columns
        .iter()
        .filter(|(n, _)| Some(*n) != index)
        .map(|(n, a)| {
            let (p, np) = pandas_type(a);
            serde_json::json!({"name": n, "field_name": n, "pandas_type": p, "numpy_type": np, "metadata": null})
        })
        .collect();
    if let Some(ix) = index {
        cols.push(serde_json::json!({"name": ix, "field_name": ix, "pandas_type": "unicode", "numpy_type": "object", "metadata": null}));
    }
    let meta = serde_json::json!({
        "index_columns": index.map(|i| vec![i]).unwrap_or_default(),
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": cols,
        "creator": {"library": "pyarrow", "version": "15.0.0"},
        "pandas_version": "2.2.0",
    });
    let schema = Arc::new(
        batch
            .schema()
            .as_ref()
            .clone()
            .with_metadata(std::collections::HashMap::from([("pandas".to_string(), meta.to_string())])),
    );
    let batch = RecordBatch::try_new(schema.clone(), batch.columns().to_vec()).unwrap();
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    buf
}

fn strs(v: &[&str]) -> ArrayRef {
    Arc::new(StringArray::from(v.to_vec()))
}
fn f64s(v: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(v))
}

/// The egomotion table of the analytic drive: ~100 Hz with ±1 ms jitter.
pub fn egomotion_parquet() -> Vec<u8> {
    let mut ts = Vec::new();
    let mut k = 0i64;
    loop {
        let jitter = ((k * 7919) % 21 - 10) * 100;
        let t = EGO_START_US + k * 10_000 + if k == 0 { 0 } else { jitter };
        if t > DURATION_US {
            break;
        }
        ts.push(t);
        k += 1;
    }
    ts.push(DURATION_US);
    let mut c: Vec<Vec<f64>> = vec![Vec::new(); 13];
    for &t in &ts {
        let t_s = t as f64 / 1e6;
        let [x, y, z, yaw] = anchor_pose(t_s);
        let v = V0 + A * t_s;
        let q = [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()];
        let row = [
            q[0],
            q[1],
            q[2],
            q[3],
            x,
            y,
            z,
            v * yaw.cos(),
            v * yaw.sin(),
            0.0,
            A * yaw.cos() - v * v / RADIUS_M * yaw.sin(),
            A * yaw.sin() + v * v / RADIUS_M * yaw.cos(),
            0.0,
        ];
        for (col, val) in c.iter_mut().zip(row) {
            col.push(val);
        }
    }
    let names = ["qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az"];
    let mut cols: Vec<(&str, ArrayRef)> = vec![("timestamp", Arc::new(Int64Array::from(ts.clone())) as ArrayRef)];
    for (n, v) in names.iter().zip(c) {
        cols.push((n, f64s(v)));
    }
    cols.push(("curvature", f64s(vec![1.0 / RADIUS_M; ts.len()])));
    parquet(cols, None)
}

/// An H.264 mp4 of solid-colour frames (frame k has `frame_colour(k)`), key frames every 12,
/// with B-frames, encoded by the ffmpeg CLI.
pub fn video_mp4(dir: &Path, frames: usize) -> Vec<u8> {
    let out = dir.join("fixture.mp4");
    let mut child = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s"])
        .arg(format!("{WIDTH}x{HEIGHT}"))
        .args(["-r", "30", "-i", "-", "-c:v", "libx264", "-preset", "ultrafast", "-g", "12", "-bf", "2"])
        .args(["-pix_fmt", "yuv420p", "-crf", "10"])
        .arg(&out)
        .stdin(Stdio::piped())
        .spawn()
        .expect("the ffmpeg CLI encodes the test video (HINT: apt-get install ffmpeg)");
    {
        let stdin = child.stdin.as_mut().unwrap();
        let mut frame = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
        for k in 0..frames {
            let c = frame_colour(k);
            for px in frame.chunks_exact_mut(3) {
                px.copy_from_slice(&c);
            }
            stdin.write_all(&frame).unwrap();
        }
    }
    assert!(child.wait().unwrap().success(), "ffmpeg failed to encode the fixture");
    std::fs::read(&out).unwrap()
}

fn write_zip(path: &Path, members: &[(String, Vec<u8>)]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    // Stored, as the dataset's zips.
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, bytes) in members {
        z.start_file(name.as_str(), opts).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
}

pub const FEATURES_CSV: &str = r#"feature,directory,chunk_path,clip_files_in_zip
camera_front_wide_120fov,camera,camera/camera_front_wide_120fov/camera_front_wide_120fov.chunk_{chunk_id:04d}.zip,"{""video"": ""{clip_id}.camera_front_wide_120fov.mp4"", ""frame_timestamps"": ""{clip_id}.camera_front_wide_120fov.timestamps.parquet"", ""blurred_boxes"": ""{clip_id}.camera_front_wide_120fov.blurred_boxes.parquet""}"
egomotion,labels,labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip,"{""egomotion"": ""{clip_id}.egomotion.parquet""}"
camera_intrinsics,calibration,calibration/camera_intrinsics/camera_intrinsics.chunk_{chunk_id:04d}.parquet,
"#;

/// Intrinsics of the first good clip (the second has none: defaults).
pub const FW_POLY_1: f64 = 70.0;
pub const CX: f64 = 81.0;
pub const CY: f64 = 47.0;

/// Builds the fixture under `root`.
pub fn build(root: &Path) {
    std::fs::create_dir_all(root.join("metadata")).unwrap();
    std::fs::write(root.join("features.csv"), FEATURES_CSV).unwrap();
    let all = [GOOD[0], GOOD[1], CORRUPT, ABSENT, BAD_VIDEO];
    let chunks: Vec<i64> = vec![0, 0, 0, 1, 0];
    std::fs::write(
        root.join("clip_index.parquet"),
        parquet(
            vec![
                ("clip_id", strs(&all)),
                ("chunk", Arc::new(Int64Array::from(chunks.clone()))),
                ("split", strs(&["train", "val", "train", "train", "train"])),
            ],
            Some("clip_id"),
        ),
    )
    .unwrap();
    let yes = |n| Arc::new(BooleanArray::from(vec![true; n])) as ArrayRef;
    std::fs::write(
        root.join("metadata/feature_presence.parquet"),
        parquet(
            vec![("clip_id", strs(&all)), ("egomotion", yes(5)), (CAMERA, yes(5)), ("camera_intrinsics", yes(5))],
            Some("clip_id"),
        ),
    )
    .unwrap();
    std::fs::write(
        root.join("metadata/data_collection.parquet"),
        parquet(vec![("clip_id", strs(&all)), ("country", strs(&["US"; 5]))], Some("clip_id")),
    )
    .unwrap();

    let ego = egomotion_parquet();
    let mut ego_members: Vec<(String, Vec<u8>)> =
        GOOD.iter().chain([&BAD_VIDEO]).map(|c| (format!("{c}.egomotion.parquet"), ego.clone())).collect();
    ego_members.push((format!("{CORRUPT}.egomotion.parquet"), b"PAR1 this is not parquet".to_vec()));
    write_zip(&root.join("labels/egomotion/egomotion.chunk_0000.zip"), &ego_members);
    write_zip(
        &root.join("labels/egomotion/egomotion.chunk_0001.zip"),
        &[(format!("{ABSENT}.egomotion.parquet"), ego.clone())],
    );

    let ts = frame_timestamps();
    let tmp = root.join("..").join("ffmpeg-work");
    std::fs::create_dir_all(&tmp).unwrap();
    let mp4 = video_mp4(&tmp, ts.len());
    let ts_parquet = parquet(vec![("timestamp", Arc::new(Int64Array::from(ts.clone())) as ArrayRef)], None);
    let boxes = parquet(vec![("timestamp", Arc::new(Int64Array::from(Vec::<i64>::new())) as ArrayRef)], None);
    let mut cam: Vec<(String, Vec<u8>)> = Vec::new();
    for c in GOOD.iter().chain([&CORRUPT]) {
        cam.push((format!("{c}.{CAMERA}.mp4"), mp4.clone()));
        cam.push((format!("{c}.{CAMERA}.timestamps.parquet"), ts_parquet.clone()));
        cam.push((format!("{c}.{CAMERA}.blurred_boxes.parquet"), boxes.clone()));
    }
    cam.push((format!("{BAD_VIDEO}.{CAMERA}.mp4"), mp4[..mp4.len() / 50].to_vec()));
    cam.push((format!("{BAD_VIDEO}.{CAMERA}.timestamps.parquet"), ts_parquet.clone()));
    write_zip(&root.join(format!("camera/{CAMERA}/{CAMERA}.chunk_0000.zip")), &cam);

    let mut intr: Vec<(&str, ArrayRef)> = vec![
        ("clip_id", strs(&[GOOD[0]])),
        ("camera_id", strs(&[CAMERA])),
        ("width", Arc::new(Int64Array::from(vec![WIDTH as i64]))),
        ("height", Arc::new(Int64Array::from(vec![HEIGHT as i64]))),
        ("cx", f64s(vec![CX])),
        ("cy", f64s(vec![CY])),
    ];
    let names = ["fw_poly_0", "fw_poly_1", "fw_poly_2", "fw_poly_3", "fw_poly_4"];
    let bw = ["bw_poly_0", "bw_poly_1", "bw_poly_2", "bw_poly_3", "bw_poly_4"];
    for (i, n) in names.iter().enumerate() {
        intr.push((n, f64s(vec![if i == 1 { FW_POLY_1 } else { 0.0 }])));
    }
    for (i, n) in bw.iter().enumerate() {
        intr.push((n, f64s(vec![if i == 1 { 1.0 / FW_POLY_1 } else { 0.0 }])));
    }
    let dir = root.join("calibration/camera_intrinsics");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("camera_intrinsics.chunk_0000.parquet"), parquet(intr, None)).unwrap();
}
