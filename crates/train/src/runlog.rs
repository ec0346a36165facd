//! A run's log: the metrics JSONL every trainer appends to (cut back to the resumed step on
//! `--resume`), and the summary a run ends with.

use crate::checkpoint;
use anyhow::Result;
use std::io::Write;
use std::path::Path;

/// What a run ends with.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub final_train_loss: f64,
    pub best_eval_loss: Option<f64>,
    pub wall_s: f64,
}

/// Appends one JSON line to the metrics file.
pub fn append_jsonl(path: &Path, value: &serde_json::Value) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    writeln!(f, "{value}")?;
    Ok(())
}

/// Drops the metrics after `step` (they belong to the lost part of a resumed run).
pub fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    checkpoint::retain_steps(path, |s| s <= step)
}
