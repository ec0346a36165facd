//! π-Drive training: `config` (TOML, presets, overrides), `data` (normalised, tokenized batches
//! from shards), `bc` (behavior cloning), `grpo` (Flow-GRPO), `grpo_closed`
//! (its closed-loop mode: returns from the policy's own drives), `rollout` (candidates, rewards and the
//! flow-loss surrogate shared by GRPO and DPO), `dpo` (the Flow-DPO ablation) and `judge`
//! (its preference judges and their on-disk cache), `checkpoint` (atomic checkpoints, exact resume, policy
//! loading), `vision` (pre-training the vision tower on scene labels), `ema` (the moving average
//! of the trained weights), `progress` (bars on a terminal, plain lines in a log).
pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod dagger;
pub mod data;
pub mod dpo;
pub mod ema;
pub mod grpo;
pub mod grpo_closed;
pub mod init;
pub mod judge;
pub mod optim;
pub mod parallel;
pub mod progress;
pub mod rollout;
pub mod runlog;
pub mod scene;
pub mod vision;

pub use config::TrainConfig;
