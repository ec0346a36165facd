//! Behavior cloning (paper §3.1): the flow-matching loss on driving chunks, AdamW with warm-up and
//! cosine decay, global gradient-norm clipping, periodic eval loss, atomic checkpoints, exact resume.

use crate::checkpoint::{self, TrainState};
use crate::config::TrainConfig;
use crate::data::{BatchOptions, HostBatch, ModelNorm, Prepared, assemble, batch_indices, load_split, step_rng};
use anyhow::{Context, Result};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use indicatif::{ProgressBar, ProgressStyle};
use pidrive_model::prompt::{BuiltinVocab, Tokenizer};
use pidrive_model::{Pi05, Weights};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Streams of `data::step_rng`.
const TRAIN_STREAM: u64 = 2;
const EVAL_STREAM: u64 = 3;

/// Global L2 norm of all gradients, and scaling them in place (torch's `clip_grad_norm_`; burn's
/// own clipping is per parameter).
struct GradNorm<'a> {
    grads: &'a mut GradientsParams,
    sum_sq: f64,
    scale: Option<f64>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        match self.scale {
            None => {
                if let Some(g) = self.grads.get::<D>(param.id) {
                    self.sum_sq += g.square().sum().into_scalar::<f32>() as f64;
                }
            }
            Some(s) => {
                if let Some(g) = self.grads.remove::<D>(param.id) {
                    self.grads.register(param.id, g.mul_scalar(s));
                }
            }
        }
    }
}

/// Clips the gradients to `max_norm` (global) and returns the norm before clipping.
pub fn clip_grad_norm(model: &Pi05, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let mut v = GradNorm { grads, sum_sq: 0.0, scale: None };
    model.visit(&mut v);
    let norm = v.sum_sq.sqrt();
    if norm > max_norm && norm.is_finite() {
        let mut s = GradNorm { grads: v.grads, sum_sq: 0.0, scale: Some(max_norm / (norm + 1e-6)) };
        model.visit(&mut s);
    }
    norm
}

/// The model a run starts from: random (structural init: zero adaRMS gates, as LeRobot), or a
/// pretrained π0.5 checkpoint whose action projections are re-initialised for our action space.
pub fn initial_model(cfg: &TrainConfig, device: &Device) -> Result<Pi05> {
    let mcfg = cfg.model_config();
    let model = match &cfg.init_checkpoint {
        None => Pi05::new(&mcfg, &Weights::random(cfg.seed, device))?,
        Some(path) => {
            let mut map = pidrive_model::weights::read_safetensors(path)
                .with_context(|| format!("init checkpoint {}", path.display()))?;
            let dropped: Vec<String> = map
                .keys()
                .filter(|k| k.starts_with("action_in_proj.") || k.starts_with("action_out_proj."))
                .cloned()
                .collect();
            for k in &dropped {
                map.remove(k);
            }
            Pi05::new_reinit(&mcfg, map, &["action_in_proj.", "action_out_proj."], cfg.seed, device)?
        }
    };
    Ok(model.prepare_finetune(&cfg.finetune_mode().map_err(anyhow::Error::msg)?, cfg.seed))
}

pub fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay)
}

/// AdamW (ε = 1e-8), as every trainer uses it.
pub fn optimizer_with(beta1: f64, beta2: f64, weight_decay: f64) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(beta1 as f32)
        .with_beta_2(beta2 as f32)
        .with_epsilon(1e-8)
        .with_weight_decay(weight_decay as f32)
        .init()
}

/// What a run ends with.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub final_train_loss: f64,
    pub best_eval_loss: Option<f64>,
    pub wall_s: f64,
}

/// The eval flow loss on fixed (noise, time) draws of the first `cfg.eval_batches` val batches.
pub fn eval_loss(
    model: &Pi05,
    val: &[Prepared],
    cfg: &TrainConfig,
    norm: &ModelNorm,
    tokenizer: &dyn Tokenizer,
    device: &Device,
) -> Result<f64> {
    let mcfg = &model.cfg;
    let opts = BatchOptions {
        command_dropout: 0.0,
        time_beta: (cfg.time_beta_alpha, cfg.time_beta_beta),
        blank_images: false,
        drop_all_commands: false,
    };
    let (mut total, mut n) = (0.0, 0usize);
    for k in 0..cfg.eval_batches {
        let idx: Vec<usize> = (0..cfg.batch_size).map(|i| (k * cfg.batch_size + i) % val.len()).collect();
        let b = assemble(val, &idx, mcfg, norm, tokenizer, &opts, &mut step_rng(cfg.seed, EVAL_STREAM, k as u64))?;
        let loss = model
            .compute_loss(&b.observation(device), b.actions(device), b.noise(device), &b.time)
            .mean()
            .into_scalar::<f32>() as f64;
        total += loss;
        n += 1;
    }
    Ok(total / n.max(1) as f64)
}

pub(crate) fn append_jsonl(path: &Path, value: &serde_json::Value) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    writeln!(f, "{value}")?;
    Ok(())
}

/// Runs (or resumes) behavior cloning into `run`. `stop_after` ends early after that many
/// completed steps (tests: "stop" a run), saving a checkpoint.
pub fn train(
    cfg: &TrainConfig,
    run: &Path,
    resume: bool,
    stop_after: Option<usize>,
    show_progress: bool,
) -> Result<TrainSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    let device = Device::flex().autodiff();
    let mcfg = cfg.model_config();
    let tokenizer = BuiltinVocab::new();
    anyhow::ensure!(
        mcfg.vocab_size >= BuiltinVocab::SIZE,
        "preset {} has a vocabulary of {} < the built-in {}",
        cfg.preset,
        mcfg.vocab_size,
        BuiltinVocab::SIZE
    );

    let train_data = load_split(&cfg.data, "train", mcfg.vision.image_size, None)?;
    let val_data = load_split(&cfg.data, "val", mcfg.vision.image_size, Some(cfg.eval_batches * cfg.batch_size))?;
    let samples: Vec<_> = train_data.iter().map(|p| p.sample.clone()).collect();
    let norm = ModelNorm::fit(&samples).context("normalisation stats of the train split")?;

    let mut model = initial_model(cfg, &device)?;
    let mut optim = optimizer(cfg);
    let mut state = TrainState { step: 0, best_eval_loss: None, best_step: None };
    let metrics = run.join("metrics.jsonl");
    if resume && let Some(dir) = checkpoint::latest(run)? {
        (model, optim, state) = checkpoint::restore(&dir, cfg, model, optim)?;
        // Metrics after the checkpoint belong to the lost part of the run.
        truncate_metrics(&metrics, state.step)?;
    } else {
        let _ = std::fs::remove_file(&metrics);
    }
    std::fs::write(run.join("config.toml"), cfg.to_toml())?;
    std::fs::write(run.join("norm_stats.json"), serde_json::to_string_pretty(&norm)?)?;

    let end = stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = if show_progress { ProgressBar::new(cfg.steps as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("bc {bar:40} {pos}/{len} steps  loss {msg}  eta {eta}").expect("template"),
    );
    bar.set_position(state.step as u64);
    let opts = BatchOptions {
        command_dropout: cfg.command_dropout,
        time_beta: (cfg.time_beta_alpha, cfg.time_beta_beta),
        blank_images: false,
        drop_all_commands: false,
    };

    // Batches are assembled one step ahead on a second thread.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(usize, HostBatch)>>(2);
    let mut last_loss = f64::NAN;
    std::thread::scope(|scope| -> Result<()> {
        let (data, mcfg, norm, opts, tokenizer) = (&train_data, &mcfg, &norm, &opts, &tokenizer);
        let first = state.step;
        scope.spawn(move || {
            for step in first..end {
                let idx = batch_indices(data.len(), cfg.batch_size, cfg.seed, step);
                let b = assemble(
                    data,
                    &idx,
                    mcfg,
                    norm,
                    tokenizer,
                    opts,
                    &mut step_rng(cfg.seed, TRAIN_STREAM, step as u64),
                );
                if tx.send(b.map(|b| (step, b))).is_err() {
                    break;
                }
            }
        });
        for _ in state.step..end {
            let (step, batch) = rx.recv().context("data thread ended early")??;
            let t = Instant::now();
            let loss = model
                .compute_loss(&batch.observation(&device), batch.actions(&device), batch.noise(&device), &batch.time)
                .mean();
            let loss_value = loss.clone().into_scalar::<f32>() as f64;
            anyhow::ensure!(
                loss_value.is_finite(),
                "step {step}: the training loss is {loss_value}; stopping (the last good checkpoint is kept under {})",
                run.display()
            );
            let mut grads = GradientsParams::from_grads(loss.backward(), &model);
            let grad_norm = clip_grad_norm(&model, &mut grads, cfg.grad_clip_norm);
            let lr = cfg.lr_at(step);
            model = optim.step(lr, model, grads);
            state.step = step + 1;
            last_loss = loss_value;
            let sps = batch.batch_size() as f64 / t.elapsed().as_secs_f64();
            append_jsonl(
                &metrics,
                &serde_json::json!({"step": state.step, "train/loss": loss_value, "lr": lr, "grad_norm": grad_norm, "samples_per_s": sps}),
            )?;
            bar.set_position(state.step as u64);
            bar.set_message(format!("{loss_value:.4}"));
            let eval_now = state.step.is_multiple_of(cfg.eval_every) || state.step == cfg.steps;
            let mut improved = false;
            if eval_now {
                let e = eval_loss(&model.valid(), &val_data, cfg, norm, tokenizer, &device.clone().without_autodiff())?;
                append_jsonl(&metrics, &serde_json::json!({"step": state.step, "eval/loss": e}))?;
                if state.best_eval_loss.is_none_or(|b| e < b) {
                    state.best_eval_loss = Some(e);
                    state.best_step = Some(state.step);
                    improved = true;
                }
            }
            if state.step.is_multiple_of(cfg.save_every) || state.step == end || improved {
                let dir = checkpoint::save(run, &model, &optim, state.step, &state, &cfg.to_toml(), norm)?;
                if improved {
                    checkpoint::mark_best(run, &dir)?;
                }
            }
        }
        Ok(())
    })?;
    bar.finish();
    Ok(TrainSummary {
        steps: state.step,
        final_train_loss: last_loss,
        best_eval_loss: state.best_eval_loss,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Drops the metrics after `step` (they belong to the lost part of a resumed run).
pub(crate) fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    checkpoint::retain_steps(path, |s| s <= step)
}
