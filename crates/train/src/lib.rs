//! π-Drive training: `config` (TOML, presets, overrides), `data` (normalised, tokenized batches
//! from shards), `bc` (behavior cloning), `checkpoint` (atomic checkpoints, exact resume, policy
//! loading).
pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod data;

pub use config::TrainConfig;
