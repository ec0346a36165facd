//! Parquet shards of `Sample`s. The schema is documented in docs/SHARDS.md and readable from
//! Python with pandas/pyarrow; list columns hold the trajectories, JSON columns the nested scene.
//!
//! Layout of a data set directory:
//!   manifest.json               schema version, generator, per-split shard list with row counts
//!   <split>/shard-NNNNN.parquet `ROWS_PER_SHARD` rows each, row groups of `ROWS_PER_GROUP`
//! Shards are written to `*.tmp` and renamed, so a killed writer never leaves a partial shard.

use arrow_array::builder::{BinaryBuilder, BooleanBuilder, Float64Builder, Int32Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, Float64Array, Int32Array, ListArray, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{HISTORY, HORIZON};
use pidrive_core::sample::{CameraInfo, Sample};
use pidrive_core::scene::{Command, EgoState, SceneContext};
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub const SCHEMA_VERSION: u32 = 1;
pub const ROWS_PER_SHARD: usize = 512;
pub const ROWS_PER_GROUP: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{file}: row {row}: {message}")]
    Row { file: String, row: usize, message: String },
}

fn file_err(file: &Path, message: impl std::fmt::Display) -> ShardError {
    ShardError::File { file: file.display().to_string(), message: message.to_string() }
}

/// Runs one step of Parquet decoding of `file`. The parquet crate panics on some corrupt metadata
/// (a negative column offset, found by the `shard` fuzz target), so a panic inside it becomes this
/// file's error instead of taking the process down.
fn guarded<T>(file: &Path, f: impl FnOnce() -> Result<T, ShardError>) -> Result<T, ShardError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(file_err(file, format!("corrupt Parquet: the decoder gave up ({what})")))
    })
}

fn list_f64() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Float64, false)))
}

/// The Arrow schema of a shard (see docs/SHARDS.md).
pub fn schema() -> Schema {
    let mut fields = vec![
        Field::new("clip_id", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("scenario", DataType::Utf8, false),
        Field::new("is_night", DataType::Boolean, false),
        Field::new("command", DataType::Utf8, false),
        Field::new("command_source", DataType::Utf8, false),
        Field::new("image_png", DataType::Binary, false),
        Field::new("image_width", DataType::Int32, false),
        Field::new("image_height", DataType::Int32, false),
        Field::new("camera_json", DataType::Utf8, false),
    ];
    for name in [
        "history_x",
        "history_y",
        "history_heading",
        "future_x",
        "future_y",
        "future_heading",
        "action_accel",
        "action_curvature",
    ] {
        fields.push(Field::new(name, list_f64(), false));
    }
    fields.push(Field::new("v0_mps", DataType::Float64, false));
    for name in EgoState::FIELDS {
        fields.push(Field::new(format!("ego_{name}"), DataType::Float64, false));
    }
    fields.push(Field::new("scene_json", DataType::Utf8, false));
    // Added after schema 1's first shards: a reader takes its absence for one frame per clip.
    fields.push(Field::new("prev_image_png", DataType::Binary, false));
    Schema::new(fields).with_metadata(std::collections::HashMap::from([(
        "pidrive.schema_version".to_string(),
        SCHEMA_VERSION.to_string(),
    )]))
}

/// Converts samples to one record batch.
pub fn to_batch(samples: &[Sample]) -> RecordBatch {
    let mut strings: Vec<StringBuilder> = (0..6).map(|_| StringBuilder::new()).collect();
    let mut night = BooleanBuilder::new();
    let mut image = BinaryBuilder::new();
    let (mut iw, mut ih) = (Int32Builder::new(), Int32Builder::new());
    let mut camera = StringBuilder::new();
    let mut lists: Vec<ListBuilder<Float64Builder>> = (0..8)
        .map(|_| ListBuilder::new(Float64Builder::new()).with_field(Field::new("item", DataType::Float64, false)))
        .collect();
    let mut scalars: Vec<Float64Builder> = (0..5).map(|_| Float64Builder::new()).collect();
    let mut scene = StringBuilder::new();
    let mut prev_image = BinaryBuilder::new();
    for s in samples {
        for (b, v) in strings.iter_mut().zip([&s.clip_id, &s.split, &s.source, &s.scenario]) {
            b.append_value(v);
        }
        night.append_value(s.is_night);
        strings[4].append_value(s.command.as_str());
        strings[5].append_value(&s.command_source);
        image.append_value(&s.image_png);
        iw.append_value(s.camera.width as i32);
        ih.append_value(s.camera.height as i32);
        camera.append_value(serde_json::to_string(&s.camera).expect("camera serialises"));
        let cols: [Vec<f64>; 8] = [
            s.history.iter().map(|p| p.x).collect(),
            s.history.iter().map(|p| p.y).collect(),
            s.history.iter().map(|p| p.heading).collect(),
            s.future.iter().map(|p| p.x).collect(),
            s.future.iter().map(|p| p.y).collect(),
            s.future.iter().map(|p| p.heading).collect(),
            s.actions.iter().map(|a| a[0]).collect(),
            s.actions.iter().map(|a| a[1]).collect(),
        ];
        for (b, c) in lists.iter_mut().zip(cols) {
            b.values().append_slice(&c);
            b.append(true);
        }
        scalars[0].append_value(s.v0_mps);
        for (b, v) in scalars[1..].iter_mut().zip(s.ego_state.to_array()) {
            b.append_value(v);
        }
        scene.append_value(serde_json::to_string(&s.scene).expect("scene serialises"));
        prev_image.append_value(&s.prev_image_png);
    }
    let mut columns: Vec<ArrayRef> = Vec::new();
    let mut strings = strings.into_iter();
    for _ in 0..4 {
        columns.push(Arc::new(strings.next().unwrap().finish()));
    }
    columns.push(Arc::new(night.finish()));
    columns.push(Arc::new(strings.next().unwrap().finish()));
    columns.push(Arc::new(strings.next().unwrap().finish()));
    columns.push(Arc::new(image.finish()));
    columns.push(Arc::new(iw.finish()));
    columns.push(Arc::new(ih.finish()));
    columns.push(Arc::new(camera.finish()));
    for mut b in lists {
        columns.push(Arc::new(b.finish()));
    }
    for mut b in scalars {
        columns.push(Arc::new(b.finish()));
    }
    columns.push(Arc::new(scene.finish()));
    columns.push(Arc::new(prev_image.finish()));
    RecordBatch::try_new(Arc::new(schema()), columns).expect("batch matches schema")
}

/// Writes one shard atomically (`path.tmp`, then rename).
pub fn write_shard(path: &Path, samples: &[Sample]) -> Result<(), ShardError> {
    let tmp = path.with_extension("parquet.tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(ROWS_PER_GROUP))
        .set_created_by("pidrive".to_string())
        .build();
    let mut writer = ArrowWriter::try_new(file, Arc::new(schema()), Some(props)).map_err(|e| file_err(&tmp, e))?;
    for chunk in samples.chunks(ROWS_PER_GROUP) {
        writer.write(&to_batch(chunk)).map_err(|e| file_err(&tmp, e))?;
    }
    let file = writer.into_inner().map_err(|e| file_err(&tmp, e))?;
    file.sync_all().map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))?;
    sync_parent(path).map_err(|e| file_err(path, e))
}

/// Makes a rename into `path`'s directory durable (the directory entry itself is fsynced).
pub fn sync_parent(path: &Path) -> std::io::Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => std::fs::File::open(dir)?.sync_all(),
        _ => Ok(()),
    }
}

/// The SHA-256 of a file, lowercase hex (the manifest's per-shard checksum).
pub fn file_sha256(path: &Path) -> Result<String, ShardError> {
    use sha2::Digest;
    let mut file = std::fs::File::open(path).map_err(|e| file_err(path, e))?;
    let mut hasher = sha2::Sha256::new();
    std::io::copy(&mut file, &mut hasher).map_err(|e| file_err(path, e))?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, file: &Path) -> Result<&'a T, ShardError> {
    batch
        .column_by_name(name)
        .ok_or_else(|| {
            file_err(file, format!("missing column {name:?} (is this a pidrive shard of schema {SCHEMA_VERSION}?)"))
        })?
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| file_err(file, format!("column {name:?} has the wrong type")))
}

fn list_values(list: &ListArray, i: usize) -> Vec<f64> {
    let v = list.value(i);
    v.as_any().downcast_ref::<Float64Array>().map(|a| a.values().to_vec()).unwrap_or_default()
}

/// Decodes the rows of a record batch; `first_row` is the batch's offset in the shard, used in
/// error messages.
pub fn from_batch(batch: &RecordBatch, file: &Path, first_row: usize) -> Result<Vec<Sample>, ShardError> {
    let s = |name| column::<StringArray>(batch, name, file);
    let (clip_id, split, source, scenario, command, command_source, camera, scene) = (
        s("clip_id")?,
        s("split")?,
        s("source")?,
        s("scenario")?,
        s("command")?,
        s("command_source")?,
        s("camera_json")?,
        s("scene_json")?,
    );
    let night = column::<BooleanArray>(batch, "is_night", file)?;
    let image = column::<BinaryArray>(batch, "image_png", file)?;
    let prev_image = match batch.column_by_name("prev_image_png") {
        None => None,
        Some(_) => Some(column::<BinaryArray>(batch, "prev_image_png", file)?),
    };
    let _ = column::<Int32Array>(batch, "image_width", file)?;
    let l = |name| column::<ListArray>(batch, name, file);
    let lists = [
        l("history_x")?,
        l("history_y")?,
        l("history_heading")?,
        l("future_x")?,
        l("future_y")?,
        l("future_heading")?,
        l("action_accel")?,
        l("action_curvature")?,
    ];
    let f = |name: &str| column::<Float64Array>(batch, name, file);
    let v0 = f("v0_mps")?;
    let ego: Vec<&Float64Array> = EgoState::FIELDS.iter().map(|n| f(&format!("ego_{n}"))).collect::<Result<_, _>>()?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for i in 0..batch.num_rows() {
        let row = first_row + i;
        let bad = |message: String| ShardError::Row { file: file.display().to_string(), row, message };
        let vals: Vec<Vec<f64>> = lists.iter().map(|c| list_values(c, i)).collect();
        let poses = |x: &[f64], y: &[f64], h: &[f64]| -> Vec<Pose2> {
            x.iter().zip(y).zip(h).map(|((x, y), h)| Pose2::new(*x, *y, *h)).collect()
        };
        let history = poses(&vals[0], &vals[1], &vals[2]);
        let future = poses(&vals[3], &vals[4], &vals[5]);
        if history.len() != vals[0].len().max(vals[1].len()).max(vals[2].len())
            || future.len() != vals[3].len().max(vals[4].len()).max(vals[5].len())
        {
            return Err(bad("trajectory columns have different lengths".into()));
        }
        if vals[6].len() != future.len() || vals[7].len() != future.len() {
            return Err(bad(format!("{} actions for {} future poses", vals[6].len(), future.len())));
        }
        if history.len() != HISTORY || future.len() != HORIZON {
            return Err(bad(format!(
                "{} history and {} future poses (a sample has {HISTORY} and {HORIZON})",
                history.len(),
                future.len()
            )));
        }
        check_values(&vals, v0, &ego, i).map_err(bad)?;
        let command: Command = command.value(i).parse().map_err(|e| bad(format!("{e}")))?;
        let camera: CameraInfo = serde_json::from_str(camera.value(i)).map_err(|e| bad(format!("camera_json: {e}")))?;
        let scene: SceneContext = serde_json::from_str(scene.value(i)).map_err(|e| bad(format!("scene_json: {e}")))?;
        let png = image.value(i);
        let is_png = |png: &[u8]| png.len() >= 8 && &png[..8] == b"\x89PNG\r\n\x1a\n";
        if !is_png(png) {
            return Err(bad("image_png is not a PNG".into()));
        }
        let prev_png = prev_image.map(|c| c.value(i)).unwrap_or_default();
        if !prev_png.is_empty() && !is_png(prev_png) {
            return Err(bad("prev_image_png is neither empty nor a PNG".into()));
        }
        out.push(Sample {
            clip_id: clip_id.value(i).to_string(),
            split: split.value(i).to_string(),
            source: source.value(i).to_string(),
            scenario: scenario.value(i).to_string(),
            is_night: night.value(i),
            command,
            command_source: command_source.value(i).to_string(),
            image_png: png.to_vec(),
            prev_image_png: prev_png.to_vec(),
            camera,
            history,
            future,
            actions: vals[6].iter().zip(&vals[7]).map(|(a, k)| [*a, *k]).collect(),
            v0_mps: v0.value(i),
            ego_state: EgoState::from_array([ego[0].value(i), ego[1].value(i), ego[2].value(i), ego[3].value(i)]),
            scene,
        });
    }
    Ok(out)
}

/// Largest |x|, |y| of a stored pose (m): 6.4 s at 70 m/s is 450 m.
const MAX_OFFSET_M: f64 = 1000.0;
/// Plausible speeds (m/s; a fit at standstill may dip just below zero).
const MIN_SPEED_MPS: f64 = -1.0;
const MAX_SPEED_MPS: f64 = 70.0;

/// A row's numbers in range: poses and actions finite and within `MAX_OFFSET_M`, no nulls, the
/// speed and the ego state plausible.
fn check_values(lists: &[Vec<f64>], v0: &Float64Array, ego: &[&Float64Array], i: usize) -> Result<(), String> {
    let names = ["history_x", "history_y", "history_heading", "future_x", "future_y", "future_heading"];
    for (name, vals) in names.iter().zip(lists) {
        if let Some(v) = vals.iter().find(|v| !v.is_finite() || v.abs() > MAX_OFFSET_M) {
            return Err(format!("{name} holds {v} (finite, |value| ≤ {MAX_OFFSET_M} expected)"));
        }
    }
    for (name, vals) in ["action_accel", "action_curvature"].iter().zip(&lists[6..8]) {
        if let Some(v) = vals.iter().find(|v| !v.is_finite() || v.abs() > 100.0) {
            return Err(format!("{name} holds {v} (finite, |value| ≤ 100 expected)"));
        }
    }
    if v0.is_null(i) || ego.iter().any(|c| c.is_null(i)) {
        return Err("v0_mps or an ego_* column is null".into());
    }
    let v = v0.value(i);
    let speeds = MIN_SPEED_MPS..=MAX_SPEED_MPS;
    if !speeds.contains(&v) {
        return Err(format!("v0_mps = {v} (a speed in [{MIN_SPEED_MPS}, {MAX_SPEED_MPS}] m/s expected)"));
    }
    let state: Vec<f64> = ego.iter().map(|c| c.value(i)).collect();
    if state.iter().any(|x| !x.is_finite()) || !speeds.contains(&state[0]) {
        return Err(format!("ego state {state:?} (finite, speed in [{MIN_SPEED_MPS}, {MAX_SPEED_MPS}] m/s expected)"));
    }
    Ok(())
}

/// One shard file opened for reading: its row count and row-group boundaries.
pub struct ShardFile {
    pub path: PathBuf,
    pub rows: usize,
    group_starts: Vec<usize>,
    /// The split every row's `split` column must name (set when read as part of a split).
    pub expect_split: Option<String>,
}

impl ShardFile {
    pub fn open(path: &Path) -> Result<Self, ShardError> {
        guarded(path, || Self::open_unguarded(path))
    }

    fn open_unguarded(path: &Path) -> Result<Self, ShardError> {
        let file = std::fs::File::open(path).map_err(|e| file_err(path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| file_err(path, format!("not a readable Parquet file (truncated or corrupt?): {e}")))?;
        let meta = builder.metadata();
        let mut group_starts = Vec::new();
        let mut rows = 0usize;
        for rg in meta.row_groups() {
            group_starts.push(rows);
            rows += rg.num_rows() as usize;
        }
        Ok(Self { path: path.to_path_buf(), rows, group_starts, expect_split: None })
    }

    /// Reads one row group (decoding every row in it).
    pub fn read_group(&self, group: usize) -> Result<Vec<Sample>, ShardError> {
        guarded(&self.path, || self.read_group_unguarded(group))
    }

    fn read_group_unguarded(&self, group: usize) -> Result<Vec<Sample>, ShardError> {
        let file = std::fs::File::open(&self.path).map_err(|e| file_err(&self.path, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| file_err(&self.path, e))?
            .with_row_groups(vec![group])
            .with_batch_size(ROWS_PER_GROUP.max(1024))
            .build()
            .map_err(|e| file_err(&self.path, e))?;
        let mut out = Vec::new();
        let mut row = self.group_starts[group];
        for batch in reader {
            let batch = batch.map_err(|e| ShardError::Row {
                file: self.path.display().to_string(),
                row,
                message: format!("cannot decode row group {group}: {e}"),
            })?;
            let n = batch.num_rows();
            let samples = from_batch(&batch, &self.path, row)?;
            if let Some(split) = &self.expect_split
                && let Some(k) = samples.iter().position(|s| &s.split != split)
            {
                return Err(ShardError::Row {
                    file: self.path.display().to_string(),
                    row: row + k,
                    message: format!(
                        "the split column says {:?} but the file is read as split {split:?} (copied from another split?)",
                        samples[k].split
                    ),
                });
            }
            out.extend(samples);
            row += n;
        }
        Ok(out)
    }

    pub fn groups(&self) -> usize {
        self.group_starts.len()
    }

    /// The row group holding `row` and the row's index inside it.
    pub fn locate(&self, row: usize) -> (usize, usize) {
        let g = match self.group_starts.binary_search(&row) {
            Ok(g) => g,
            Err(g) => g - 1,
        };
        (g, row - self.group_starts[g])
    }
}
