//! A data set directory: `manifest.json` plus per-split shards (see `shard`).

use crate::shard::{ROWS_PER_SHARD, SCHEMA_VERSION, ShardError, ShardFile, write_shard};
use pidrive_core::sample::Sample;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// Relative to the data set directory.
    pub file: String,
    pub rows: usize,
    /// SHA-256 of the file as written (hex), verified on open: any changed byte is an error
    /// naming the file. Data sets written before checksums have none (then unverified).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

impl ShardEntry {
    /// The entry of a written shard `dir/file`, its checksum computed from the file.
    pub fn of_file(dir: &Path, file: String, rows: usize) -> Result<Self, DatasetError> {
        let sha256 = Some(crate::shard::file_sha256(&dir.join(&file))?);
        Ok(Self { file, rows, sha256 })
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SplitEntry {
    pub rows: usize,
    pub shards: Vec<ShardEntry>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub schema_version: u32,
    /// `synthetic` or `physical_ai_av`.
    pub source: String,
    /// How the data was made (the generator's config, seed, …), free-form.
    pub generator: serde_json::Value,
    pub splits: BTreeMap<String, SplitEntry>,
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Shard(#[from] ShardError),
    #[error("{path}: {message}")]
    Manifest { path: String, message: String },
    #[error("split {split:?} not in {dir} (has: {have})")]
    NoSplit { split: String, dir: String, have: String },
    #[error("row {index} out of range: split {split:?} has {rows} rows")]
    OutOfRange { split: String, index: usize, rows: usize },
}

impl Manifest {
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("manifest.json")
    }

    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        let path = Self::path(dir);
        let err = |message: String| DatasetError::Manifest { path: path.display().to_string(), message };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| err(format!("{e} (HINT: run `pidrive synth --out {}` first)", dir.display())))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if m.schema_version != SCHEMA_VERSION {
            return Err(err(format!("schema version {} but this build reads {SCHEMA_VERSION}", m.schema_version)));
        }
        Ok(m)
    }

    /// Writes atomically.
    pub fn save(&self, dir: &Path) -> Result<(), DatasetError> {
        let path = Self::path(dir);
        let tmp = path.with_extension("json.tmp");
        let err =
            |e: std::io::Error| DatasetError::Manifest { path: path.display().to_string(), message: e.to_string() };
        std::fs::write(&tmp, serde_json::to_string_pretty(self).expect("manifest serialises")).map_err(err)?;
        std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(err)?;
        std::fs::rename(&tmp, &path).map_err(err)?;
        crate::shard::sync_parent(&path).map_err(err)
    }

    /// The manifest's own consistency: no shard listed twice (in one split or two), every
    /// split's row count the sum of its shards', and no `.parquet` file in a split's folder
    /// that the manifest does not list.
    pub fn check(&self, dir: &Path) -> Result<(), DatasetError> {
        let err = |message: String| DatasetError::Manifest { path: Self::path(dir).display().to_string(), message };
        let mut seen = std::collections::BTreeMap::new();
        for (split, entry) in &self.splits {
            for s in &entry.shards {
                if let Some(other) = seen.insert(s.file.clone(), split.clone()) {
                    return Err(err(format!("{} is listed twice (splits {other:?} and {split:?})", s.file)));
                }
            }
            let sum: usize = entry.shards.iter().map(|s| s.rows).sum();
            if sum != entry.rows {
                return Err(err(format!("split {split:?} says {} rows but its shards hold {sum}", entry.rows)));
            }
            let Ok(listing) = std::fs::read_dir(dir.join(split)) else { continue };
            for f in listing.flatten() {
                let name = format!("{split}/{}", f.file_name().to_string_lossy());
                if name.ends_with(".parquet") && !seen.contains_key(&name) {
                    return Err(err(format!("{name} is in the data set but not in the manifest")));
                }
            }
        }
        Ok(())
    }
}

/// Writes one split's samples into shards of `ROWS_PER_SHARD`, in order.
pub struct SplitWriter {
    dir: PathBuf,
    split: String,
    pending: Vec<Sample>,
    entry: SplitEntry,
}

impl SplitWriter {
    pub fn new(dir: &Path, split: &str) -> Result<Self, DatasetError> {
        let sub = dir.join(split);
        let err =
            |e: std::io::Error| DatasetError::Manifest { path: sub.display().to_string(), message: e.to_string() };
        std::fs::create_dir_all(&sub).map_err(err)?;
        // A split is written whole: shards of an earlier, longer write into this folder would be
        // unlisted leftovers (`Manifest::check` refuses them).
        for f in std::fs::read_dir(&sub).map_err(err)?.flatten() {
            let name = f.file_name().to_string_lossy().to_string();
            if name.ends_with(".parquet") || name.ends_with(".parquet.tmp") {
                std::fs::remove_file(f.path()).map_err(err)?;
            }
        }
        Ok(Self { dir: dir.to_path_buf(), split: split.to_string(), pending: Vec::new(), entry: SplitEntry::default() })
    }

    pub fn push(&mut self, sample: Sample) -> Result<(), DatasetError> {
        self.pending.push(sample);
        if self.pending.len() == ROWS_PER_SHARD {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), DatasetError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let file = format!("{}/shard-{:05}.parquet", self.split, self.entry.shards.len());
        write_shard(&self.dir.join(&file), &self.pending)?;
        self.entry.rows += self.pending.len();
        self.entry.shards.push(ShardEntry::of_file(&self.dir, file, self.pending.len())?);
        self.pending.clear();
        Ok(())
    }

    pub fn finish(mut self) -> Result<SplitEntry, DatasetError> {
        self.flush()?;
        Ok(self.entry)
    }
}

/// Read access to one split: random access by index and a streaming iterator.
pub struct SplitReader {
    pub split: String,
    shards: Vec<ShardFile>,
    /// Cumulative row offsets of the shards.
    starts: Vec<usize>,
    rows: usize,
    /// The last row group read: (shard, group) and its samples.
    cache: Option<((usize, usize), Vec<Sample>)>,
}

impl SplitReader {
    pub fn open(dir: &Path, split: &str) -> Result<Self, DatasetError> {
        let manifest = Manifest::load(dir)?;
        manifest.check(dir)?;
        let entry = manifest.splits.get(split).ok_or_else(|| DatasetError::NoSplit {
            split: split.into(),
            dir: dir.display().to_string(),
            have: manifest.splits.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
        let mut shards = Vec::new();
        let mut starts = Vec::new();
        let mut rows = 0;
        for s in &entry.shards {
            let path = dir.join(&s.file);
            if let Some(want) = &s.sha256 {
                let got = crate::shard::file_sha256(&path)?;
                if &got != want {
                    return Err(ShardError::File {
                        file: path.display().to_string(),
                        message: format!(
                            "checksum mismatch (sha256 {got}, the manifest says {want}): the file changed after it was written"
                        ),
                    }
                    .into());
                }
            }
            let mut shard = ShardFile::open(&path)?;
            shard.expect_split = Some(split.to_string());
            if shard.rows != s.rows {
                return Err(ShardError::File {
                    file: shard.path.display().to_string(),
                    message: format!(
                        "has {} rows but the manifest says {} (truncated or replaced?)",
                        shard.rows, s.rows
                    ),
                }
                .into());
            }
            starts.push(rows);
            rows += shard.rows;
            shards.push(shard);
        }
        Ok(Self { split: split.into(), shards, starts, rows, cache: None })
    }

    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// The sample at `index` (reads and caches its row group).
    pub fn get(&mut self, index: usize) -> Result<Sample, DatasetError> {
        if index >= self.rows {
            return Err(DatasetError::OutOfRange { split: self.split.clone(), index, rows: self.rows });
        }
        let shard = match self.starts.binary_search(&index) {
            Ok(s) => s,
            Err(s) => s - 1,
        };
        let (group, offset) = self.shards[shard].locate(index - self.starts[shard]);
        if self.cache.as_ref().is_none_or(|(k, _)| *k != (shard, group)) {
            self.cache = Some(((shard, group), self.shards[shard].read_group(group)?));
        }
        Ok(self.cache.as_ref().unwrap().1[offset].clone())
    }

    /// Streams every sample in order, one row group in memory at a time.
    pub fn iter(&self) -> impl Iterator<Item = Result<Sample, DatasetError>> + '_ {
        self.shards.iter().flat_map(|shard| {
            (0..shard.groups()).flat_map(move |g| match shard.read_group(g) {
                Ok(v) => v.into_iter().map(Ok).collect::<Vec<_>>(),
                Err(e) => vec![Err(DatasetError::from(e))],
            })
        })
    }

    /// Finds a sample by clip id (a linear scan).
    pub fn find(&self, clip_id: &str) -> Result<Option<Sample>, DatasetError> {
        for s in self.iter() {
            let s = s?;
            if s.clip_id == clip_id {
                return Ok(Some(s));
            }
        }
        Ok(None)
    }
}
