//! Per-channel normalisation statistics, computed from data and saved as JSON.
//!
//! Two forms, both stored: the action space's z-score `(x − μ)/σ` (DESIGN.md §1; Alpamayo's released
//! stats are accel μ 0.0290 σ 0.6810, curvature μ 0.000269 σ 0.02615) and π0.5's quantile form
//! `(x − q01)/(q99 − q01 + 1e-6)·2 − 1` (openpi `normalize.py`). Guards against the blow-ups users
//! of openpi and LeRobot hit (openpi #814, LeRobot #2255): a channel whose spread is below
//! `MIN_SPREAD` is an error at fit time, and normalised values are clamped to ±`MAX_ABS_NORMALISED`.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Spread (σ or q99 − q01) below which a channel is considered constant.
pub const MIN_SPREAD: f64 = 1e-6;
/// Normalised values are clamped to this magnitude (quantile form is ±1 on the data's bulk).
pub const MAX_ABS_NORMALISED: f64 = 10.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    pub name: String,
    pub mean: f64,
    pub std: f64,
    pub q01: f64,
    pub q99: f64,
    pub min: f64,
    pub max: f64,
    pub count: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub channels: Vec<ChannelStats>,
}

#[derive(Debug, thiserror::Error)]
pub enum NormError {
    #[error("channel {name:?} has no finite values")]
    Empty { name: String },
    #[error(
        "channel {name:?} is near-constant (spread {spread:.3e} < {MIN_SPREAD:e}); normalising it would blow values up. HINT: drop the channel or check the data"
    )]
    Degenerate { name: String, spread: f64 },
    #[error("channel {name:?} contains a non-finite value")]
    NonFinite { name: String },
    #[error("stats have {have} channels, data has {got}")]
    Arity { have: usize, got: usize },
    #[error("reading or writing {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("parsing {path}: {source}")]
    Json { path: String, source: serde_json::Error },
}

/// Linear-interpolated quantile of sorted data (numpy's default).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl ChannelStats {
    pub fn fit(name: &str, values: &[f64]) -> Result<Self, NormError> {
        if values.iter().any(|v| !v.is_finite()) {
            return Err(NormError::NonFinite { name: name.into() });
        }
        if values.is_empty() {
            return Err(NormError::Empty { name: name.into() });
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let mut sorted = values.to_vec();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let stats = Self {
            name: name.into(),
            mean,
            std,
            q01: quantile(&sorted, 0.01),
            q99: quantile(&sorted, 0.99),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            count: values.len(),
        };
        let spread = stats.std.min(stats.q99 - stats.q01);
        if spread < MIN_SPREAD {
            return Err(NormError::Degenerate { name: name.into(), spread });
        }
        Ok(stats)
    }

    pub fn zscore(&self, x: f64) -> f64 {
        ((x - self.mean) / self.std).clamp(-MAX_ABS_NORMALISED, MAX_ABS_NORMALISED)
    }
    pub fn un_zscore(&self, z: f64) -> f64 {
        z * self.std + self.mean
    }
    pub fn quantile_normalise(&self, x: f64) -> f64 {
        ((x - self.q01) / (self.q99 - self.q01 + 1e-6) * 2.0 - 1.0).clamp(-MAX_ABS_NORMALISED, MAX_ABS_NORMALISED)
    }
    pub fn quantile_unnormalise(&self, y: f64) -> f64 {
        (y + 1.0) / 2.0 * (self.q99 - self.q01 + 1e-6) + self.q01
    }
}

impl NormStats {
    /// Fits one `ChannelStats` per column of `rows`.
    pub fn fit(names: &[&str], rows: &[Vec<f64>]) -> Result<Self, NormError> {
        let channels = names
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let column: Vec<f64> = rows.iter().map(|r| r[c]).collect();
                ChannelStats::fit(name, &column)
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { channels })
    }

    pub fn zscore(&self, x: &[f64]) -> Result<Vec<f64>, NormError> {
        self.map(x, ChannelStats::zscore)
    }
    pub fn un_zscore(&self, x: &[f64]) -> Result<Vec<f64>, NormError> {
        self.map(x, ChannelStats::un_zscore)
    }
    pub fn quantile_normalise(&self, x: &[f64]) -> Result<Vec<f64>, NormError> {
        self.map(x, ChannelStats::quantile_normalise)
    }
    pub fn quantile_unnormalise(&self, x: &[f64]) -> Result<Vec<f64>, NormError> {
        self.map(x, ChannelStats::quantile_unnormalise)
    }

    fn map(&self, x: &[f64], f: fn(&ChannelStats, f64) -> f64) -> Result<Vec<f64>, NormError> {
        if x.len() != self.channels.len() {
            return Err(NormError::Arity { have: self.channels.len(), got: x.len() });
        }
        Ok(x.iter().zip(&self.channels).map(|(v, c)| f(c, *v)).collect())
    }

    pub fn save_json(&self, path: &Path) -> Result<(), NormError> {
        let io = |source| NormError::Io { path: path.display().to_string(), source };
        let text = serde_json::to_string_pretty(self).expect("stats serialise");
        std::fs::write(path, text).map_err(io)
    }

    pub fn load_json(path: &Path) -> Result<Self, NormError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| NormError::Io { path: path.display().to_string(), source })?;
        serde_json::from_str(&text).map_err(|source| NormError::Json { path: path.display().to_string(), source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_and_invert() {
        let values: Vec<f64> = (0..=100).map(|i| i as f64).collect();
        let c = ChannelStats::fit("a", &values).unwrap();
        assert!((c.mean - 50.0).abs() < 1e-12);
        assert!((c.q01 - 1.0).abs() < 1e-12 && (c.q99 - 99.0).abs() < 1e-12);
        assert!((c.quantile_normalise(99.0) - 1.0).abs() < 1e-6);
        assert!((c.un_zscore(c.zscore(37.0)) - 37.0).abs() < 1e-9);
        assert!((c.quantile_unnormalise(c.quantile_normalise(37.0)) - 37.0).abs() < 1e-9);
    }

    #[test]
    fn near_constant_channel_is_refused() {
        let err = ChannelStats::fit("speed", &[3.0; 50]).unwrap_err();
        assert!(matches!(err, NormError::Degenerate { .. }), "{err}");
    }

    #[test]
    fn outliers_are_bounded() {
        let values: Vec<f64> = (0..100).map(|i| i as f64 * 0.01).collect();
        let c = ChannelStats::fit("a", &values).unwrap();
        assert_eq!(c.quantile_normalise(1e9), MAX_ABS_NORMALISED);
    }

    #[test]
    fn json_round_trip() {
        let stats = NormStats::fit(&["a", "b"], &[vec![0.0, 1.0], vec![1.0, 3.0], vec![2.0, 2.0]]).unwrap();
        let dir = std::env::temp_dir().join(format!("pidrive-norm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("stats.json");
        stats.save_json(&path).unwrap();
        assert_eq!(NormStats::load_json(&path).unwrap(), stats);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
