//! π-Drive training: `config` (TOML, presets, overrides), `data` (normalised, tokenized batches
//! from shards), `bc` (behavior cloning), `grpo` (Flow-GRPO), `rollout` (candidates, rewards and the
//! flow-loss surrogate shared by GRPO and DPO), `checkpoint` (atomic checkpoints, exact resume, policy
//! loading).
pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod grpo;
pub mod rollout;

pub use config::TrainConfig;
