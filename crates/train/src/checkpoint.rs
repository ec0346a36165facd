//! Checkpoints, written atomically, and loading a trained policy.
//!
//! ```text
//! RUN/config.toml  RUN/metrics.jsonl  RUN/norm_stats.json
//! RUN/checkpoints/step-NNNNNN/   model.safetensors  (LeRobot layout, LoRA merged: for inference/interop;
//!                                                    with BC's `ema_decay` the weight average)
//!                                model.bpk, optim.bpk (burn records with stable param ids: exact resume)
//!                                ema.bpk            (BC with `ema_decay`: the average, to resume it)
//!                                state.json, config.toml, model_config.json, norm_stats.json
//! RUN/latest                     text: the newest complete checkpoint's path, relative to RUN
//! RUN/best/                      the best-by-eval checkpoint (same files)
//! ```
//! A checkpoint is written into `checkpoints/.tmp-step-N` and renamed when complete; `latest` is
//! replaced by rename after that. A process killed at any point leaves `latest` pointing at a
//! complete checkpoint (the half-written temporary directory is ignored and removed next time).

use anyhow::{Context, Result};
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use pidrive_model::Pi05;
use pidrive_model::policy::ModelNorm;
pub use pidrive_model::policy::{Policy, load_policy, resolve};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps completed.
    pub step: usize,
    pub best_eval_loss: Option<f64>,
    pub best_step: Option<usize>,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::File::open(&tmp)?.sync_all()?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    pidrive_data::shard::sync_parent(path).with_context(|| format!("syncing the folder of {}", path.display()))
}

pub fn checkpoint_name(step: usize) -> String {
    format!("step-{step:06}")
}

/// Writes a complete checkpoint directory atomically and points `RUN/latest` at it.
/// `step` names the checkpoint; `state` is the trainer's resume state (`state.json`), `config_toml` its config (`config.toml`).
pub fn save(
    run: &Path,
    model: &Pi05,
    optim: &ModuleOptimizer,
    step: usize,
    state: &impl Serialize,
    config_toml: &str,
    norm: &ModelNorm,
) -> Result<PathBuf> {
    save_with(run, model, optim, step, state, config_toml, norm, |_| Ok(()))
}

/// `save`, with `extra` writing a trainer's own files into the checkpoint before it is renamed
/// into place (vision pre-training: its regression head).
#[allow(clippy::too_many_arguments)]
pub fn save_with(
    run: &Path,
    model: &Pi05,
    optim: &ModuleOptimizer,
    step: usize,
    state: &impl Serialize,
    config_toml: &str,
    norm: &ModelNorm,
    extra: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    save_policy(run, model, model, optim, step, state, config_toml, norm, extra)
}

/// `save_with`, exporting `policy` (BC's weight average, `ema::Ema`) as `model.safetensors`
/// while `model.bpk` keeps the training weights `model` that a resume continues from.
#[allow(clippy::too_many_arguments)]
pub fn save_policy(
    run: &Path,
    model: &Pi05,
    policy: &Pi05,
    optim: &ModuleOptimizer,
    step: usize,
    state: &impl Serialize,
    config_toml: &str,
    norm: &ModelNorm,
    extra: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    let dir = run.join("checkpoints");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating the checkpoint folder {}", dir.display()))?;
    let name = checkpoint_name(step);
    let tmp = dir.join(format!(".tmp-{name}"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    write_files(&tmp, model, policy, Some(optim), state, config_toml, norm)?;
    extra(&tmp)?;
    sync_folder(&tmp)?;
    let done = dir.join(&name);
    if done.exists() {
        std::fs::remove_dir_all(&done)?;
    }
    std::fs::rename(&tmp, &done)?;
    pidrive_data::shard::sync_parent(&done)?;
    write_atomic(&run.join("latest"), format!("checkpoints/{name}\n").as_bytes())?;
    Ok(done)
}

#[allow(clippy::too_many_arguments)]
fn write_files(
    dir: &Path,
    model: &Pi05,
    policy: &Pi05,
    optim: Option<&ModuleOptimizer>,
    state: &impl Serialize,
    config_toml: &str,
    norm: &ModelNorm,
) -> Result<()> {
    policy.export().save(&dir.join("model.safetensors"))?;
    model.clone().save_file(dir.join("model.bpk")).map_err(|e| anyhow::anyhow!("saving model record: {e:?}"))?;
    if let Some(o) = optim {
        o.save(dir.join("optim.bpk")).map_err(|e| anyhow::anyhow!("saving optimiser: {e:?}"))?;
    }
    std::fs::write(dir.join("state.json"), serde_json::to_string_pretty(state)?)?;
    std::fs::write(dir.join("config.toml"), config_toml)?;
    std::fs::write(dir.join("model_config.json"), serde_json::to_string_pretty(&model.cfg)?)?;
    std::fs::write(dir.join("norm_stats.json"), serde_json::to_string_pretty(norm)?)?;
    Ok(())
}

/// Makes every file of a checkpoint folder, and the folder, durable before it is renamed into
/// place (a power loss then leaves the old checkpoint or the whole new one).
fn sync_folder(dir: &Path) -> Result<()> {
    for f in std::fs::read_dir(dir)? {
        let f = f?;
        if f.file_type()?.is_file() {
            std::fs::File::open(f.path())?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// Copies a checkpoint to `RUN/best` (atomically, through a temporary directory).
pub fn mark_best(run: &Path, checkpoint: &Path) -> Result<()> {
    let tmp = run.join(".tmp-best");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    for entry in std::fs::read_dir(checkpoint)? {
        let entry = entry?;
        std::fs::copy(entry.path(), tmp.join(entry.file_name()))?;
    }
    sync_folder(&tmp)?;
    let best = run.join("best");
    if best.exists() {
        std::fs::remove_dir_all(&best)?;
    }
    std::fs::rename(&tmp, &best)?;
    pidrive_data::shard::sync_parent(&best)?;
    Ok(())
}

/// The newest complete checkpoint of a run.
pub fn latest(run: &Path) -> Result<Option<PathBuf>> {
    let pointer = run.join("latest");
    if !pointer.exists() {
        return Ok(None);
    }
    let rel = std::fs::read_to_string(&pointer)?;
    let dir = run.join(rel.trim());
    anyhow::ensure!(
        dir.join("state.json").exists(),
        "{} points at {}, which is incomplete",
        pointer.display(),
        dir.display()
    );
    Ok(Some(dir))
}

/// The resume state of the post-training runs (GRPO, DPO): `best_score` is lower-is-better
/// (−reward or ADE, by the run's `select_by`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PostState {
    pub step: usize,
    pub best_score: Option<f64>,
    pub best_step: Option<usize>,
}

/// Resumes from checkpoint `dir`: checks that its `config.toml` equals `cfg`, then loads the
/// model record, the optimiser and `state.json`. Every trainer's `--resume` goes through here.
pub fn restore<C, S>(dir: &Path, cfg: &C, model: Pi05, optim: ModuleOptimizer) -> Result<(Pi05, ModuleOptimizer, S)>
where
    C: serde::de::DeserializeOwned + PartialEq,
    S: serde::de::DeserializeOwned,
{
    let saved: C = toml::from_str(&std::fs::read_to_string(dir.join("config.toml"))?)?;
    anyhow::ensure!(
        saved == *cfg,
        "--resume with a different config than {} (HINT: resume with the saved config.toml)",
        dir.display()
    );
    let model =
        model.try_load_file(dir.join("model.bpk")).map_err(|e| anyhow::anyhow!("loading model record: {e:?}"))?;
    let optim = optim.load(dir.join("optim.bpk")).map_err(|e| anyhow::anyhow!("loading optimiser: {e:?}"))?;
    let state = serde_json::from_str(&std::fs::read_to_string(dir.join("state.json"))?)?;
    Ok((model, optim, state))
}

/// Keeps the lines of a JSONL log whose `step` satisfies `keep` (a resumed run drops what
/// belongs to the lost part of the run). A missing file is fine.
pub fn retain_steps(path: &Path, keep: impl Fn(usize) -> bool) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| keep(s as usize))
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(path, kept)?;
    Ok(())
}
