//! `pidrive import pai`: the whole import, in parallel and resumable.
//!
//! **Plan.** Clips of `clip_index.parquet` (split override applied) are kept when they have a
//! split (and one of `--split` if given) and both their egomotion and camera chunk zips exist
//! under the root (a partial download is normal; the rest are counted, never dropped silently);
//! sorted by (split, chunk, clip id); cut into units of `clips_per_shard` clips. Unit `k` of split
//! `s` becomes `OUT/s/shard-k.parquet` plus `OUT/s/shard-k.done.json` (rows, failures, label
//! counts), both written atomically, the marker last. The plan's fingerprint (options and clip
//! list) is kept in `OUT/import_plan.json`; a re-run with the same plan skips every unit whose
//! marker exists, and a different plan is refused.
//!
//! **Work.** `threads` workers take units in order; clips of a unit are imported one after
//! another (FFmpeg decodes with `decoder_threads` each). A clip that fails (corrupt zip,
//! parquet or mp4; no valid t0; kinematics) is recorded with its stage, file and reason in the
//! unit's marker and in `OUT/failures.jsonl`, and counted in `OUT/import_summary.json`.
//! At the end the manifest lists every non-empty shard.

use crate::ImportError;
use crate::clip::{ClipFailure, ClipInputs, Intrinsics, SampleConfig, build_samples};
use crate::egomotion::Egomotion;
use crate::label::LabelPipeline;
use crate::layout::{ClipEntry, Features, load_clip_index};
use crate::table::Table;
use crate::video::VideoSource;
use indicatif::ProgressBar;
use pidrive_data::{Manifest, SCHEMA_VERSION, ShardEntry, SplitEntry};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImportOptions {
    pub root: PathBuf,
    pub out: PathBuf,
    /// The camera feature (`features.csv` row) whose frames become the images.
    pub camera: String,
    pub egomotion_feature: String,
    pub intrinsics_feature: String,
    /// `splits/<name>.parquet` to apply (`None`: `splits/default.parquet` if present).
    pub split_name: Option<String>,
    /// Only these splits (empty: all).
    pub splits: Vec<String>,
    /// Only the first N clips of the plan.
    pub limit: Option<usize>,
    pub clips_per_shard: usize,
    pub threads: usize,
    pub sample: SampleConfig,
}

impl ImportOptions {
    pub fn new(root: &Path, out: &Path) -> Self {
        Self {
            root: root.to_path_buf(),
            out: out.to_path_buf(),
            camera: "camera_front_wide_120fov".into(),
            egomotion_feature: "egomotion".into(),
            intrinsics_feature: "camera_intrinsics".into(),
            split_name: None,
            splits: Vec::new(),
            limit: None,
            clips_per_shard: 32,
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            sample: SampleConfig::default(),
        }
    }
}

/// One unit's record (`shard-NNNNN.done.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UnitRecord {
    pub split: String,
    /// Relative to the output directory.
    pub shard: String,
    pub rows: usize,
    pub clips: usize,
    pub clips_ok: usize,
    pub failures: Vec<ClipFailure>,
    pub label_problems: Vec<String>,
    pub commands: BTreeMap<String, usize>,
    pub command_sources: BTreeMap<String, usize>,
    pub clips_with_intrinsics: usize,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ImportSummary {
    pub clips_in_index: usize,
    /// No split label (after the split override).
    pub clips_without_split: usize,
    /// Left out by `--split`.
    pub clips_other_splits: usize,
    /// Egomotion or camera chunk zip not under the root.
    pub clips_without_local_chunks: usize,
    pub missing_chunk_files: Vec<String>,
    pub clips_planned: usize,
    pub clips_imported: usize,
    pub clips_failed: usize,
    pub failures_by_stage: BTreeMap<String, usize>,
    pub samples: usize,
    pub samples_by_split: BTreeMap<String, usize>,
    pub commands: BTreeMap<String, usize>,
    pub command_sources: BTreeMap<String, usize>,
    /// Samples whose primary labeller failed (geometric fallback used); reasons in failures.jsonl.
    pub label_fallbacks: usize,
    pub clips_with_intrinsics: usize,
    pub shards: usize,
    pub units_resumed: usize,
    pub units_run: usize,
    pub clips_run: usize,
    pub elapsed_s: f64,
    /// Clips imported by this run per second of wall time.
    pub clips_per_s: f64,
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> ImportError {
    ImportError::file(&path.display().to_string(), e)
}

fn write_atomic(path: &Path, text: &str) -> Result<(), ImportError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// The bytes of `member` in the zip at `zip_path`.
pub fn read_zip_member(zip_path: &Path, member: &str) -> Result<Vec<u8>, String> {
    let file = std::fs::File::open(zip_path).map_err(|e| e.to_string())?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| format!("not a readable zip: {e}"))?;
    let mut entry = archive.by_name(member).map_err(|e| format!("member {member:?}: {e}"))?;
    let mut bytes = Vec::with_capacity(entry.size() as usize);
    entry.read_to_end(&mut bytes).map_err(|e| format!("member {member:?} is corrupt: {e}"))?;
    Ok(bytes)
}

struct Unit {
    split: String,
    index: usize,
    clips: Vec<ClipEntry>,
}

impl Unit {
    fn shard(&self) -> String {
        format!("{}/shard-{:05}.parquet", self.split, self.index)
    }
    fn marker(&self) -> String {
        format!("{}/shard-{:05}.done.json", self.split, self.index)
    }
}

/// Intrinsics tables read once per chunk and shared by a unit's clips.
type IntrinsicsCache = HashMap<i64, Option<std::sync::Arc<Table>>>;

struct Context<'a> {
    opts: &'a ImportOptions,
    features: &'a Features,
    labels: &'a LabelPipeline,
    temp_dir: PathBuf,
}

impl Context<'_> {
    fn fail(&self, clip: &ClipEntry, stage: &str, file: &str, reason: impl std::fmt::Display) -> Box<ClipFailure> {
        Box::new(ClipFailure {
            clip_id: clip.clip_id.clone(),
            chunk: clip.chunk,
            split: clip.split.clone(),
            stage: stage.into(),
            file: file.into(),
            reason: reason.to_string(),
        })
    }

    fn clip(
        &self,
        clip: &ClipEntry,
        intr_cache: &mut IntrinsicsCache,
    ) -> Result<crate::clip::ClipOutput, Box<ClipFailure>> {
        let (o, f) = (self.opts, self.features);
        let meta = |e: ImportError| self.fail(clip, "layout", &f.file, e);
        let ego_zip = o.root.join(f.chunk_file(&o.egomotion_feature, clip.chunk).map_err(meta)?);
        let ego_files = f.clip_files(&o.egomotion_feature, &clip.clip_id).map_err(meta)?;
        let ego_member = ego_files
            .get("egomotion")
            .or_else(|| ego_files.values().next())
            .ok_or_else(|| self.fail(clip, "layout", &f.file, "egomotion has no clip_files_in_zip member"))?;
        let ego_name = format!("{}!{ego_member}", ego_zip.display());
        let ego_bytes =
            read_zip_member(&ego_zip, ego_member).map_err(|e| self.fail(clip, "egomotion", &ego_name, e))?;
        let ego = Table::from_bytes(&ego_name, ego_bytes.into())
            .and_then(|t| Egomotion::from_table(&t))
            .map_err(|e| self.fail(clip, "egomotion", &ego_name, e))?;

        let cam_zip = o.root.join(f.chunk_file(&o.camera, clip.chunk).map_err(meta)?);
        let cam_files = f.clip_files(&o.camera, &clip.clip_id).map_err(meta)?;
        let member = |alias: &str| {
            cam_files.get(alias).cloned().ok_or_else(|| {
                self.fail(clip, "layout", &f.file, format!("{} has no {alias:?} in clip_files_in_zip", o.camera))
            })
        };
        let (video_member, ts_member) = (member("video")?, member("frame_timestamps")?);
        let ts_name = format!("{}!{ts_member}", cam_zip.display());
        let ts = read_zip_member(&cam_zip, &ts_member)
            .map_err(|e| self.fail(clip, "frame_timestamps", &ts_name, e))
            .and_then(|b| {
                Table::from_bytes(&ts_name, b.into())
                    .and_then(|t| t.i64s("timestamp"))
                    .map_err(|e| self.fail(clip, "frame_timestamps", &ts_name, e))
            })?;
        let video_name = format!("{}!{video_member}", cam_zip.display());
        let video = VideoSource::from_zip(&cam_zip, &video_member, &self.temp_dir)
            .map_err(|e| self.fail(clip, "video", &video_name, e))?;

        let intrinsics = match f.specs.get(&o.intrinsics_feature) {
            None => None,
            Some(_) => {
                let file = o.root.join(f.chunk_file(&o.intrinsics_feature, clip.chunk).map_err(meta)?);
                let table = match intr_cache.get(&clip.chunk) {
                    Some(t) => t.clone(),
                    None => {
                        let t = if file.exists() {
                            Some(std::sync::Arc::new(
                                Table::from_path(&file)
                                    .map_err(|e| self.fail(clip, "intrinsics", &file.display().to_string(), e))?,
                            ))
                        } else {
                            None
                        };
                        intr_cache.insert(clip.chunk, t.clone());
                        t
                    }
                };
                match table {
                    Some(t) => Intrinsics::from_table(&t, &clip.clip_id, &o.camera)
                        .map_err(|e| self.fail(clip, "intrinsics", &t.name, e))?,
                    None => None,
                }
            }
        };
        let inputs = ClipInputs {
            clip_id: &clip.clip_id,
            split: &clip.split,
            egomotion: &ego,
            frame_timestamps_us: &ts,
            video: &video,
            intrinsics,
        };
        build_samples(&inputs, &o.sample, self.labels).map_err(|(stage, reason)| {
            let file = match stage.as_str() {
                "video" => video_name.clone(),
                "frame_timestamps" => ts_name.clone(),
                _ => ego_name.clone(),
            };
            self.fail(clip, &stage, &file, reason)
        })
    }

    fn unit(&self, unit: &Unit, bar: &ProgressBar) -> Result<UnitRecord, ImportError> {
        let mut rec = UnitRecord { split: unit.split.clone(), shard: unit.shard(), ..Default::default() };
        let mut samples = Vec::new();
        let mut cache = IntrinsicsCache::new();
        for clip in &unit.clips {
            rec.clips += 1;
            match self.clip(clip, &mut cache) {
                Ok(out) => {
                    rec.clips_ok += 1;
                    rec.clips_with_intrinsics += out.intrinsics_from_data as usize;
                    rec.label_problems.extend(out.label_problems);
                    for s in &out.samples {
                        *rec.commands.entry(s.command.as_str().into()).or_default() += 1;
                        *rec.command_sources.entry(s.command_source.clone()).or_default() += 1;
                    }
                    samples.extend(out.samples);
                }
                Err(f) => {
                    bar.suspend(|| eprintln!("import: {} failed at {}: {}: {}", f.clip_id, f.stage, f.file, f.reason));
                    rec.failures.push(*f);
                }
            }
            bar.inc(1);
        }
        rec.rows = samples.len();
        let dir = self.opts.out.join(&unit.split);
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
        if !samples.is_empty() {
            pidrive_data::shard::write_shard(&self.opts.out.join(&rec.shard), &samples)
                .map_err(|e| ImportError::file(&rec.shard, e))?;
        }
        write_atomic(
            &self.opts.out.join(unit.marker()),
            &serde_json::to_string_pretty(&rec).expect("record serialises"),
        )?;
        Ok(rec)
    }
}

/// Runs the import; `bar` counts clips (its length is set here).
pub fn import(opts: &ImportOptions, labels: &LabelPipeline, bar: &ProgressBar) -> Result<ImportSummary, ImportError> {
    let started = Instant::now();
    crate::video::require_decoder().map_err(ImportError::Config)?;
    if opts.clips_per_shard == 0 {
        return Err(ImportError::Config("clips_per_shard must be at least 1".into()));
    }
    let features = Features::load(&opts.root.join("features.csv"))?;
    for f in [&opts.camera, &opts.egomotion_feature] {
        features.get(f)?;
    }
    let index = load_clip_index(&opts.root, opts.split_name.as_deref())?;
    let mut summary = ImportSummary { clips_in_index: index.len(), ..Default::default() };
    let clips = local_clips(opts, &features, index, &mut summary)?;
    summary.clips_planned = clips.len();
    let mut units = Vec::new();
    for (split, group) in group_by_split(&clips) {
        for (index, part) in group.chunks(opts.clips_per_shard).enumerate() {
            units.push(Unit { split: split.clone(), index, clips: part.to_vec() });
        }
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    let plan = pin_plan(opts, labels, &clips)?;

    bar.set_length(clips.len() as u64);
    let ctx = Context { opts, features: &features, labels, temp_dir: opts.out.join("tmp") };
    let records = resumed_records(opts, &units, bar, &mut summary)?;
    let (run_units, run_clips) = run_units_in_parallel(&ctx, &units, &records, bar)?;
    let records: Vec<UnitRecord> =
        records.into_iter().map(|r| r.into_inner().unwrap().expect("every unit done")).collect();
    let (splits, failures) = add_up_records(&records, &opts.out, &mut summary);
    summary.units_run = run_units;
    summary.clips_run = run_clips;
    summary.elapsed_s = started.elapsed().as_secs_f64();
    summary.clips_per_s = summary.clips_run as f64 / summary.elapsed_s.max(1e-9);
    write_atomic(&opts.out.join("failures.jsonl"), &failures)?;
    write_atomic(&opts.out.join("import_summary.json"), &serde_json::to_string_pretty(&summary).expect("summary"))?;
    let manifest = Manifest {
        schema_version: SCHEMA_VERSION,
        source: "physical_ai_av".into(),
        generator: serde_json::json!({"importer": "pidrive import pai", "plan": plan, "summary": summary}),
        splits,
    };
    manifest.save(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    Ok(summary)
}

/// The index's clips of the asked splits whose chunk files are here, sorted by (split, chunk,
/// clip) and cut to `limit`; the others are counted in `summary`.
fn local_clips(
    opts: &ImportOptions,
    features: &Features,
    index: Vec<ClipEntry>,
    summary: &mut ImportSummary,
) -> Result<Vec<ClipEntry>, ImportError> {
    let mut chunk_ok: BTreeMap<i64, bool> = BTreeMap::new();
    let mut clips = Vec::new();
    for c in index {
        if c.split.is_empty() {
            summary.clips_without_split += 1;
            continue;
        }
        if !opts.splits.is_empty() && !opts.splits.contains(&c.split) {
            summary.clips_other_splits += 1;
            continue;
        }
        let ok = match chunk_ok.get(&c.chunk) {
            Some(ok) => *ok,
            None => {
                let mut ok = true;
                for feat in [&opts.egomotion_feature, &opts.camera] {
                    let file = features.chunk_file(feat, c.chunk)?;
                    if !opts.root.join(&file).is_file() {
                        ok = false;
                        summary.missing_chunk_files.push(file);
                    }
                }
                chunk_ok.insert(c.chunk, ok);
                ok
            }
        };
        if ok {
            clips.push(c);
        } else {
            summary.clips_without_local_chunks += 1;
        }
    }
    clips.sort_by(|a, b| (&a.split, a.chunk, &a.clip_id).cmp(&(&b.split, b.chunk, &b.clip_id)));
    if let Some(n) = opts.limit {
        clips.truncate(n);
    }
    Ok(clips)
}

/// The plan's fingerprint (options, labeller, clip list), written on a first run and required
/// equal on a resumed one: a resumed import must be the same import.
fn pin_plan(
    opts: &ImportOptions,
    labels: &LabelPipeline,
    clips: &[ClipEntry],
) -> Result<serde_json::Value, ImportError> {
    let mut fingerprinted = opts.clone();
    fingerprinted.threads = 0;
    fingerprinted.out = PathBuf::new();
    // The dataset may move; the clip list below pins what it holds.
    fingerprinted.root = PathBuf::new();
    fingerprinted.sample.decoder_threads = 0;
    let plan = serde_json::json!({
        "options": fingerprinted,
        "labeller": labels.primary.name(),
        "clips": clips.len(),
        "clip_list_fnv1a": format!("{:016x}", pidrive_core::fnv1a(
            clips.iter().map(|c| format!("{}/{}/{}\n", c.split, c.chunk, c.clip_id)).collect::<String>().as_bytes())),
    });
    let plan_path = opts.out.join("import_plan.json");
    let plan_text = serde_json::to_string_pretty(&plan).expect("plan serialises");
    match std::fs::read_to_string(&plan_path) {
        Ok(old) if old != plan_text => {
            return Err(ImportError::Config(format!(
                "{} holds an import with other options, labeller or clips; use a fresh --out (or delete it) \
                 to import differently",
                opts.out.display()
            )));
        }
        Ok(_) => {}
        Err(_) => write_atomic(&plan_path, &plan_text)?,
    }
    Ok(plan)
}

/// One slot per unit, filled with the records of units an earlier run finished.
fn resumed_records(
    opts: &ImportOptions,
    units: &[Unit],
    bar: &ProgressBar,
    summary: &mut ImportSummary,
) -> Result<Vec<Mutex<Option<UnitRecord>>>, ImportError> {
    let records: Vec<Mutex<Option<UnitRecord>>> = units.iter().map(|_| Mutex::new(None)).collect();
    for (u, slot) in units.iter().zip(&records) {
        let marker = opts.out.join(u.marker());
        if let Ok(text) = std::fs::read_to_string(&marker) {
            let rec: UnitRecord = serde_json::from_str(&text).map_err(|e| io_err(&marker, e))?;
            if rec.rows > 0 && !opts.out.join(&rec.shard).is_file() {
                return Err(io_err(&marker, format!("says {} rows but {} is missing", rec.rows, rec.shard)));
            }
            summary.units_resumed += 1;
            bar.inc(u.clips.len() as u64);
            *slot.lock().unwrap() = Some(rec);
        }
    }
    Ok(records)
}

/// Runs the units without a record on `opts.threads` threads (the first error stops them all);
/// the units and clips this run did.
fn run_units_in_parallel(
    ctx: &Context,
    units: &[Unit],
    records: &[Mutex<Option<UnitRecord>>],
    bar: &ProgressBar,
) -> Result<(usize, usize), ImportError> {
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let error: Mutex<Option<ImportError>> = Mutex::new(None);
    let (run_units, run_clips) = (AtomicUsize::new(0), AtomicUsize::new(0));
    std::thread::scope(|scope| {
        for _ in 0..ctx.opts.threads.max(1).min(units.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= units.len() || stop.load(Ordering::SeqCst) {
                        break;
                    }
                    if records[i].lock().unwrap().is_some() {
                        continue;
                    }
                    match ctx.unit(&units[i], bar) {
                        Ok(rec) => {
                            run_units.fetch_add(1, Ordering::SeqCst);
                            run_clips.fetch_add(rec.clips, Ordering::SeqCst);
                            *records[i].lock().unwrap() = Some(rec);
                        }
                        Err(e) => {
                            stop.store(true, Ordering::SeqCst);
                            error.lock().unwrap().get_or_insert(e);
                        }
                    }
                }
            });
        }
    });
    let _ = std::fs::remove_dir(ctx.opts.out.join("tmp"));
    if let Some(e) = error.into_inner().unwrap() {
        return Err(e);
    }
    Ok((run_units.into_inner(), run_clips.into_inner()))
}

/// The manifest's splits and the failure log (JSON lines) from every unit's record, with the
/// summary's counts added up.
fn add_up_records(
    records: &[UnitRecord],
    out: &Path,
    summary: &mut ImportSummary,
) -> (BTreeMap<String, SplitEntry>, String) {
    let mut splits: BTreeMap<String, SplitEntry> = BTreeMap::new();
    let mut failures = String::new();
    for rec in records {
        summary.clips_imported += rec.clips_ok;
        summary.clips_failed += rec.failures.len();
        summary.samples += rec.rows;
        summary.label_fallbacks += rec.label_problems.len();
        summary.clips_with_intrinsics += rec.clips_with_intrinsics;
        *summary.samples_by_split.entry(rec.split.clone()).or_default() += rec.rows;
        for (k, v) in &rec.commands {
            *summary.commands.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &rec.command_sources {
            *summary.command_sources.entry(k.clone()).or_default() += v;
        }
        for f in &rec.failures {
            *summary.failures_by_stage.entry(f.stage.clone()).or_default() += 1;
            let line = serde_json::json!({"kind": "clip_failed", "failure": f});
            failures.push_str(&format!("{line}\n"));
        }
        for p in &rec.label_problems {
            failures.push_str(&format!("{}\n", serde_json::json!({"kind": "label_fallback", "problem": p})));
        }
        if rec.rows > 0 {
            let e = splits.entry(rec.split.clone()).or_default();
            e.rows += rec.rows;
            // The checksum is read back from the written shard; an unreadable one stays without
            // (the reader fails on the file itself).
            let sha256 = pidrive_data::shard::file_sha256(&out.join(&rec.shard)).ok();
            e.shards.push(ShardEntry { file: rec.shard.clone(), rows: rec.rows, sha256 });
            summary.shards += 1;
        }
    }
    (splits, failures)
}

fn group_by_split(clips: &[ClipEntry]) -> Vec<(String, Vec<ClipEntry>)> {
    let mut out: Vec<(String, Vec<ClipEntry>)> = Vec::new();
    for c in clips {
        match out.last_mut() {
            Some((s, v)) if *s == c.split => v.push(c.clone()),
            _ => out.push((c.split.clone(), vec![c.clone()])),
        }
    }
    out
}
