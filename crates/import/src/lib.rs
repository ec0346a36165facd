//! π-Drive's importer for NVIDIA PhysicalAI-Autonomous-Vehicles (DESIGN.md §9): reads a local copy of
//! the dataset in the layout the `physical-ai-av` devkit downloads and writes shards in our
//! format (`pidrive-data`), so training and evaluation read real driving through the same
//! `SplitReader` as the synthetic data.
//!
//! - `layout`: `features.csv` (templates), `clip_index.parquet`, `splits/<name>.parquet`.
//! - `table`: parquet files and zip members as typed columns.
//! - `egomotion`: the egomotion table and the devkit's interpolator (spline + slerp).
//! - `video`: FFmpeg decoding of the camera mp4 inside its chunk zip; frame timestamps.
//! - `clip`: one clip → samples (t0 choice, t0 frame, fit, ego state, corridor, camera).
//! - `label`: navigation labellers (OpenAI-compatible VLM, geometric fallback) and their cache.
//! - `pipeline`: the parallel, resumable import with its failure log and summary.
//!
//! This is the only crate that links FFmpeg, and only with its `ffmpeg` feature; without it
//! `import` fails at once with `video::NO_DECODER` (the feature, the build command, the packages).

pub mod clip;
pub mod egomotion;
pub mod label;
pub mod layout;
pub mod pipeline;
pub mod table;
pub mod video;

pub use clip::{ClipFailure, SampleConfig};
pub use label::{GeometricLabeller, LabelCache, LabelPipeline, Labeller, VlmLabeller};
pub use pipeline::{ImportOptions, ImportSummary, import};

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{0}")]
    Config(String),
}

impl ImportError {
    pub fn file(file: &str, message: impl std::fmt::Display) -> Self {
        ImportError::File { file: file.to_string(), message: message.to_string() }
    }
}
