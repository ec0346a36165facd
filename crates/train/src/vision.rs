//! Vision pre-training on scene labels: `pidrive train vision`.
//!
//! The paper starts BC from `pi05_base`, whose SigLIP tower comes from PaliGemma's web-scale
//! pre-training and already reads roads and cars. A from-scratch `tiny` tower has no such start:
//! trained by the flow loss alone it collapses to near-constant tokens within the warm-up, and
//! frozen at its random init it keeps the image but BC does not learn to read it in 1,300 steps
//! (docs/results/bc-camera-2026-12-12.md). This stage is our stand-in for that pre-training:
//! the tower and the projector learn to regress what a front camera shows and the ego state does
//! not — where the lane goes 10–60 m ahead and whether (and how far ahead) an agent is in it —
//! from the image alone, through a linear read-out of all image tokens (one per position: a
//! read-out of the mean token learned almost nothing). The head is discarded; the checkpoint is
//! a whole π0.5 model in the LeRobot layout (the rest at BC's from-scratch init), which BC takes
//! as `init_checkpoint`. What it did: docs/results/bc-vision-2026-12-13.md.
//!
//! The labels come from each sample's scene context (`SceneContext::lane_reference`, or the
//! route where a sample has none, and `agents`), in the ego frame at t0. Synthetic clips carry
//! a real lane and real agents. Imported PhysicalAI-AV clips have neither (no maps, no obstacle
//! labels yet): their route is the realised path, so there the lane labels are the ego's own
//! future and the lead is always absent — use a pre-trained SigLIP (`init_checkpoint`) instead.

use crate::checkpoint::{self, TrainState};
use crate::config::{TrainConfig, layered, warmup_cosine};
use crate::data::{LoadedSample, batch_indices, load_split, push_chw};
use crate::init::initial_model;
use crate::optim::{clip_grad_norm, optimizer_with};
use crate::runlog::{TrainSummary, append_jsonl, truncate_metrics};
use crate::scene::{N_LABELS, SCENE_LABELS, SceneStats, load_head, masked_mse, save_head, scene_head, scene_labels};
use anyhow::{Context, Result};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use indicatif::ProgressBar;
use pidrive_model::Pi05;
use pidrive_model::nn::Linear;
use pidrive_model::policy::ModelNorm;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `pidrive train vision`'s configuration (preset → TOML file → `--set`, saved with every checkpoint).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionPretrainConfig {
    /// Model preset; the whole model is written, only the tower and projector train.
    pub preset: String,
    pub data: PathBuf,
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip_norm: f64,
    pub eval_every: usize,
    /// Validation batches per evaluation.
    pub eval_batches: usize,
    pub save_every: usize,
    /// Weight of the image tokens' constant share in the loss (`constant_share`); 0 by default
    /// (1.0 gave worse labels and a worse BC policy, docs/results/bc-vision-2026-12-13.md).
    pub center_weight: f64,
    /// The state-bin token rows of the written model (`TrainConfig::state_token_init`): BC from
    /// this checkpoint keeps them.
    pub state_token_init: String,
    /// Where it runs: `cpu`, `cuda` or `cuda:N` (`pidrive_model::DeviceSpec`; CUDA needs a build
    /// with `--features cuda`).
    #[serde(default = "crate::config::cpu")]
    pub device: String,
    /// BC's keys of the same names: the camera resolution and patch size over the preset's. BC
    /// from this tower must set the same.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patch_size: Option<usize>,
}

impl VisionPretrainConfig {
    pub fn preset(name: &str) -> Result<Self, String> {
        let bc = TrainConfig::preset(name)?;
        let base = Self {
            preset: name.into(),
            data: bc.data,
            seed: 0,
            steps: 1000,
            batch_size: 32,
            lr: 1e-3,
            warmup_steps: 100,
            final_lr_fraction: 0.1,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.95,
            grad_clip_norm: 1.0,
            eval_every: 250,
            eval_batches: 4,
            save_every: 500,
            center_weight: 0.0,
            state_token_init: bc.state_token_init,
            device: crate::config::cpu(),
            image_size: None,
            patch_size: None,
        };
        Ok(match name {
            "debug" => {
                Self { steps: 4, batch_size: 2, warmup_steps: 1, eval_every: 2, eval_batches: 1, save_every: 2, ..base }
            }
            _ => base,
        })
    }

    pub fn resolve(preset: &str, file: Option<&Path>, sets: &[String]) -> Result<Self, String> {
        let cfg: Self = layered(&Self::preset(preset)?, file, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        TrainConfig::preset(&self.preset)?;
        self.model_start().validate()?;
        crate::config::single_device(&self.device)?;
        if self.steps == 0 || self.batch_size == 0 || self.eval_every == 0 || self.save_every == 0 {
            return Err("steps, batch_size, eval_every and save_every must be positive".into());
        }
        crate::config::optimiser_ranges(
            self.lr,
            self.beta1,
            self.beta2,
            self.weight_decay,
            self.grad_clip_norm,
            self.final_lr_fraction,
        )?;
        if !(self.center_weight >= 0.0 && self.center_weight.is_finite()) {
            return Err("center_weight must be a non-negative number".into());
        }
        Ok(())
    }

    /// The BC config whose `initial_model` this stage starts from.
    fn model_start(&self) -> TrainConfig {
        TrainConfig {
            seed: self.seed,
            state_token_init: self.state_token_init.clone(),
            data: self.data.clone(),
            image_size: self.image_size,
            patch_size: self.patch_size,
            ..TrainConfig::preset(&self.preset).expect("validated preset")
        }
    }

    pub fn lr_at(&self, step: usize) -> f64 {
        warmup_cosine(self.lr, self.warmup_steps, self.steps, self.final_lr_fraction, step)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }
}

/// The model and the regression head trained together.
#[derive(Module, Debug)]
pub struct ScenePretrainer {
    pub model: Pi05,
    /// `[N·W] → [N_LABELS]` on the image tokens (a linear read-out per token position).
    pub head: Linear,
}

impl ScenePretrainer {
    /// Standardised label predictions `[B, N_LABELS]` from images `[B, 3, S, S]` in [−1, 1], and the
    /// image tokens' constant share (`constant_share`).
    pub fn forward(&self, images: Tensor<4>) -> (Tensor<2>, Tensor<1>) {
        let tokens = self.model.projector.forward(self.model.vision.forward(images)); // [B, N, W]
        let [b, n, w] = tokens.dims();
        let share = constant_share(tokens.clone());
        (self.head.forward(tokens.reshape([b, n * w])), share)
    }
}

/// How much of the image tokens is the same for every image: the squared norm of their mean
/// over the batch (per position and channel) over their mean squared norm, in [0, 1]. The
/// backbone RMS-normalises each token, so a large shared part shrinks the part that tells
/// images apart; the loss adds `center_weight` × this (it is logged either way).
pub fn constant_share(tokens: Tensor<3>) -> Tensor<1> {
    let mean = tokens.clone().mean_dim(0); // [1, N, W]
    mean.square().sum() / tokens.square().mean_dim(0).sum().add_scalar(1e-12)
}

/// The images of `indices`, `[B, 3, S, S]` in [−1, 1].
fn images(data: &[LoadedSample], indices: &[usize], size: usize, device: &Device) -> Tensor<4> {
    let mut out = Vec::with_capacity(indices.len() * 3 * size * size);
    for &i in indices {
        push_chw(&data[i].rgb, &mut out);
    }
    Tensor::from_data(TensorData::new(out, [indices.len(), 3, size, size]), device)
}

/// The standardised labels of `indices`, flattened `[B·N_LABELS]`.
fn label_rows(labels: &[[f32; N_LABELS]], indices: &[usize]) -> Vec<f32> {
    indices.iter().flat_map(|&i| labels[i]).collect()
}

/// Loads a split with its raw labels (samples without a lane or route are skipped).
fn labelled(
    dir: &Path,
    split: &str,
    size: usize,
    limit: Option<usize>,
) -> Result<(Vec<LoadedSample>, Vec<[f32; N_LABELS]>)> {
    let mut data = load_split(dir, split, size, limit)?;
    let mut labels = Vec::with_capacity(data.len());
    data.retain(|p| match scene_labels(&p.sample) {
        Some(l) => {
            labels.push(l);
            true
        }
        None => false,
    });
    anyhow::ensure!(!data.is_empty(), "no sample of split {split:?} has a lane or route to label");
    Ok((data, labels))
}

/// Validation loss (mean squared error on standardised labels) and R² per label.
fn evaluate(
    p: &ScenePretrainer,
    data: &[LoadedSample],
    labels: &[[f32; N_LABELS]],
    cfg: &VisionPretrainConfig,
    device: &Device,
) -> (f64, [f64; N_LABELS]) {
    let size = p.model.cfg.vision.image_size;
    let n = (cfg.eval_batches * cfg.batch_size).min(data.len());
    let (mut pred, mut truth) = (Vec::with_capacity(n * N_LABELS), Vec::with_capacity(n * N_LABELS));
    for chunk in (0..n).collect::<Vec<_>>().chunks(cfg.batch_size) {
        let (out, _) = p.forward(images(data, chunk, size, device));
        pred.extend(out.into_data().try_to_vec::<f32>().expect("f32 predictions"));
        truth.extend(label_rows(labels, chunk));
    }
    // Over the labels that exist (a NaN label is none).
    let (sum, count) = pred
        .iter()
        .zip(&truth)
        .filter(|(_, t)| t.is_finite())
        .fold((0.0, 0usize), |(s, n), (a, b)| (s + ((a - b) as f64).powi(2), n + 1));
    let mse = sum / count.max(1) as f64;
    let r2 = std::array::from_fn(|j| {
        let (p, t): (Vec<f64>, Vec<f64>) = pred
            .iter()
            .zip(&truth)
            .skip(j)
            .step_by(N_LABELS)
            .filter(|(_, t)| t.is_finite())
            .map(|(&a, &b)| (a as f64, b as f64))
            .unzip();
        let m = t.iter().sum::<f64>() / t.len() as f64;
        let ss_tot: f64 = t.iter().map(|x| (x - m).powi(2)).sum();
        let ss_res: f64 = p.iter().zip(&t).map(|(a, b)| (a - b).powi(2)).sum();
        if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { f64::NAN }
    });
    (mse, r2)
}

/// The written model of a finished (or stopped) run: the whole π0.5 in the LeRobot layout, the
/// `init_checkpoint` of BC.
pub fn model_path(run: &Path) -> Result<PathBuf> {
    let dir = checkpoint::latest(run)?.with_context(|| format!("{} has no checkpoint", run.display()))?;
    Ok(dir.join("model.safetensors"))
}

/// Runs (or resumes) vision pre-training into `run`; `stop_after` ends early (tests).
pub fn train(
    cfg: &VisionPretrainConfig,
    run: &Path,
    resume: bool,
    stop_after: Option<usize>,
    show_progress: bool,
) -> Result<TrainSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    let device = crate::config::single_device(&cfg.device).map_err(anyhow::Error::msg)?.autodiff();
    let start = cfg.model_start();
    let size = start.model_config().vision.image_size;
    let (train_data, raw_labels) = labelled(&cfg.data, "train", size, None)?;
    let (val_data, val_raw) = labelled(&cfg.data, "val", size, Some(cfg.eval_batches * cfg.batch_size))?;
    let stats = SceneStats::fit(&raw_labels)?;
    let labels: Vec<[f32; N_LABELS]> = raw_labels.iter().map(|l| stats.standardise(l)).collect();
    let val_labels: Vec<[f32; N_LABELS]> = val_raw.iter().map(|l| stats.standardise(l)).collect();
    let samples: Vec<_> = train_data.iter().map(|p| p.sample.clone()).collect();
    let norm = ModelNorm::fit(&samples).context("normalisation stats of the train split")?;

    let model = initial_model(&start, &device)?;
    let vc = &model.cfg.vision;
    let head = scene_head(cfg.seed, (vc.image_size / vc.patch_size).pow(2) * model.cfg.paligemma.width, &device)?;
    let mut p = ScenePretrainer { model, head };
    let mut optim = optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay);
    let mut state = TrainState { step: 0, best_eval_loss: None, best_step: None };
    let metrics = run.join("metrics.jsonl");
    if resume && let Some(dir) = checkpoint::latest(run)? {
        let (model, o, s) = checkpoint::restore(&dir, cfg, p.model, optim)?;
        let head = load_head(p.head, &dir)?;
        (p, optim, state) = (ScenePretrainer { model, head }, o, s);
        truncate_metrics(&metrics, state.step)?;
    } else {
        let _ = std::fs::remove_file(&metrics);
    }
    std::fs::write(run.join("config.toml"), cfg.to_toml())?;
    std::fs::write(run.join("scene_stats.json"), serde_json::to_string_pretty(&stats)?)?;

    let end = stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = if show_progress {
        crate::progress::bar(cfg.steps as u64, "vision", "steps", "loss")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(state.step as u64);
    let mut last_loss = f64::NAN;
    for step in state.step..end {
        let t = Instant::now();
        let idx = batch_indices(train_data.len(), cfg.batch_size, cfg.seed, step);
        let (pred, share) = p.forward(images(&train_data, &idx, size, &device));
        let mse = masked_mse(pred, &label_rows(&labels, &idx), &device);
        let share_value = share.clone().into_scalar::<f32>() as f64;
        let loss = mse.clone() + share.mul_scalar(cfg.center_weight);
        let loss_value = mse.into_scalar::<f32>() as f64;
        crate::optim::ensure_finite(step, "training loss", loss_value, run)?;
        let mut grads = GradientsParams::from_grads(loss.backward(), &p);
        let grad_norm = clip_grad_norm(&p, &mut grads, cfg.grad_clip_norm);
        crate::optim::ensure_finite(step, "gradient norm", grad_norm, run)?;
        let lr = cfg.lr_at(step);
        p = optim.step(lr, p, grads);
        state.step = step + 1;
        last_loss = loss_value;
        let sps = idx.len() as f64 / t.elapsed().as_secs_f64();
        append_jsonl(
            &metrics,
            &serde_json::json!({"step": state.step, "train/loss": loss_value, "train/constant_share": share_value, "train/lr": lr, "train/grad_norm": grad_norm, "train/samples_per_s": sps}),
        )?;
        bar.set_position(state.step as u64);
        bar.set_message(format!("{loss_value:.4}"));
        let mut improved = false;
        if state.step.is_multiple_of(cfg.eval_every) || state.step == cfg.steps {
            let (e, r2) = evaluate(&p.valid(), &val_data, &val_labels, cfg, &device.clone().without_autodiff());
            let mut row = serde_json::json!({"step": state.step, "eval/loss": e});
            for (name, v) in SCENE_LABELS.iter().zip(r2) {
                row[format!("eval/r2/{name}")] = serde_json::json!(v);
            }
            append_jsonl(&metrics, &row)?;
            if state.best_eval_loss.is_none_or(|b| e < b) {
                state.best_eval_loss = Some(e);
                state.best_step = Some(state.step);
                improved = true;
            }
        }
        if state.step.is_multiple_of(cfg.save_every) || state.step == end || improved {
            let dir = checkpoint::save_with(run, &p.model, &optim, state.step, &state, &cfg.to_toml(), &norm, |dir| {
                save_head(&p.head, dir)
            })?;
            if improved {
                checkpoint::mark_best(run, &dir)?;
            }
        }
    }
    bar.finish();
    Ok(TrainSummary {
        steps: state.step,
        final_train_loss: last_loss,
        best_eval_loss: state.best_eval_loss,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_share_is_one_for_identical_images_and_zero_for_centred_ones() {
        let device = Device::flex();
        let same = Tensor::<3>::from_data(TensorData::new(vec![0.5f32, -2.0, 0.5, -2.0], [2, 1, 2]), &device);
        assert!((constant_share(same).into_scalar::<f32>() - 1.0).abs() < 1e-6);
        let centred = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, -3.0, -1.0, 3.0], [2, 1, 2]), &device);
        assert!(constant_share(centred).into_scalar::<f32>().abs() < 1e-6);
    }
}
