//! Flow-DPO, the paper's ablation (§3.2.2, DESIGN.md §5.3).
//!
//! One step: `scenes_per_step` training scenes; `candidates` chunks each from the frozen BC policy
//! (the preference data is the reference's, as in DPO; seeded per (seed, step) so a resumed run
//! sees the same candidates and its judgements come from the cache); each scene's candidates are
//! rendered and judged into (a⁺, a⁻) or skipped with a logged reason; then one update of
//!
//!   L = −log σ(β·[Δ_θ − Δ_ref]) + λ·L_FM(a_GT),   Δ = −L_FM(a⁺) + L_FM(a⁻),
//!
//! with a⁺ and a⁻ of a pair evaluated on the same K flow draws (t, ε) under θ and under the
//! reference. λ = 0 is naive DPO; λ > 0 the paper's imitation anchor (GT chunks on their own draws).
//!
//! Every step logs L_FM(a⁺) and L_FM(a⁻) under the policy and the reference, the margin and the
//! anchor loss, so the paper's failure mode — the margin grows because L_FM(a⁻) is inflated
//! rather than L_FM(a⁺) lowered — shows in the `lfm.png` figure.

use crate::checkpoint::{self, PostState};
use crate::config::layered;
use crate::data::{BatchOptions, HostBatch, LoadedSample, assemble, batch_indices, load_split, step_rng};
use crate::judge::{HttpJudge, Judge, JudgeCache, JudgeScene, SafetyJudge, Verdict};
use crate::optim::{clip_grad_norm, optimizer_with};
use crate::rollout::{
    Candidate, Exploration, FlowDraws, eval_json, evaluate_model, sample_group, score_candidates, surrogate,
};
use crate::runlog::{append_jsonl, truncate_metrics};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use indicatif::ProgressBar;
use pidrive_core::reward::RewardConfig;
use pidrive_eval::EvalClip;
use pidrive_model::Pi05;
use pidrive_model::finetune::Finetune;
use pidrive_model::policy::{ModelNorm, load_policy};
use pidrive_model::prompt::BuiltinVocab;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const SCENE_STREAM: u64 = 20;
const CANDIDATE_STREAM: u64 = 21;
const DRAW_STREAM: u64 = 22;
const ANCHOR_STREAM: u64 = 23;

/// Every hyper-parameter of a DPO run (`config.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpoConfig {
    pub data: PathBuf,
    /// The BC checkpoint (or run): the start, the frozen reference and the candidates' source.
    pub init: PathBuf,
    pub seed: u64,
    pub steps: usize,
    pub scenes_per_step: usize,
    /// Candidates rendered and judged per scene.
    pub candidates: usize,
    /// K flow draws per pair, shared by a⁺ and a⁻.
    pub flow_draws: usize,
    /// DPO inverse temperature β (the surrogate's Δ is a difference of mean flow losses, so β is
    /// large next to token-level DPO's 0.1).
    pub beta: f64,
    /// λ of the imitation anchor λ·L_FM(a_GT); 0 is naive DPO.
    pub anchor_lambda: f64,
    /// `safety` (built in) or `http` (an OpenAI-compatible vision endpoint).
    pub judge: String,
    /// `http`: the base URL (`…/v1`); `/chat/completions` is appended.
    pub judge_url: String,
    pub judge_model: String,
    /// `http`: the environment variable holding the API key (sent as `Authorization: Bearer`).
    pub judge_api_key_env: String,
    pub judge_timeout_s: f64,
    /// Attempts per scene before it is skipped.
    pub judge_retries: usize,
    pub judge_backoff_ms: u64,
    /// `ode` or `sde` (see `rollout`), for the candidates.
    pub exploration: String,
    pub sde_noise_level: f64,
    pub lr: f64,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip_norm: f64,
    pub finetune: String,
    pub lora_rank: usize,
    pub lora_alpha: f64,
    pub time_beta_alpha: f64,
    pub time_beta_beta: f64,
    pub eval_every: usize,
    pub eval_scenes: usize,
    pub save_every: usize,
    /// `reward` (higher) or `ade` (lower) picks `best/`.
    pub select_by: String,
    /// Where it runs: `cpu`, `cuda` or `cuda:N` (`pidrive_model::DeviceSpec`; CUDA needs a build
    /// with `--features cuda`).
    #[serde(default = "crate::config::cpu")]
    pub device: String,
}

impl Default for DpoConfig {
    fn default() -> Self {
        Self {
            data: PathBuf::from("runs/data"),
            init: PathBuf::from("runs/demo/bc"),
            device: crate::config::cpu(),
            seed: 0,
            steps: 60,
            scenes_per_step: 4,
            candidates: 4,
            flow_draws: 2,
            beta: 20.0,
            anchor_lambda: 0.0,
            judge: "safety".into(),
            judge_url: String::new(),
            judge_model: "cosmos-3".into(),
            judge_api_key_env: "PIDRIVE_JUDGE_API_KEY".into(),
            judge_timeout_s: 60.0,
            judge_retries: 3,
            judge_backoff_ms: 500,
            exploration: "ode".into(),
            sde_noise_level: 0.7,
            lr: 3e-4,
            warmup_steps: 10,
            final_lr_fraction: 0.1,
            weight_decay: 0.0,
            beta1: 0.9,
            beta2: 0.95,
            grad_clip_norm: 1.0,
            finetune: "full".into(),
            lora_rank: 32,
            lora_alpha: 64.0,
            time_beta_alpha: 1.5,
            time_beta_beta: 1.0,
            eval_every: 20,
            eval_scenes: 64,
            save_every: 20,
            select_by: "reward".into(),
        }
    }
}

impl DpoConfig {
    pub fn resolve(file: Option<&Path>, sets: &[String]) -> Result<Self, String> {
        let cfg: Self = layered(&Self::default(), file, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        crate::config::single_device(&self.device)?;
        let bad = |m: &str| Err(m.to_string());
        if self.steps == 0 || self.scenes_per_step == 0 || self.flow_draws == 0 || self.judge_retries == 0 {
            return bad("steps, scenes_per_step, flow_draws and judge_retries must be positive");
        }
        if self.candidates < 2 {
            return bad("candidates must be at least 2");
        }
        if !(self.beta > 0.0 && self.beta.is_finite() && self.anchor_lambda >= 0.0 && self.anchor_lambda.is_finite()) {
            return bad("beta must be positive and anchor_lambda ≥ 0");
        }
        crate::config::optimiser_ranges(
            self.lr,
            self.beta1,
            self.beta2,
            self.weight_decay,
            self.grad_clip_norm,
            self.final_lr_fraction,
        )?;
        pidrive_core::range::Range::POSITIVE.check("judge_timeout_s", self.judge_timeout_s)?;
        match self.judge.as_str() {
            "safety" => {}
            "http" if self.judge_url.is_empty() => return bad("judge http needs judge_url (e.g. http://host:port/v1)"),
            "http" => {}
            other => return Err(format!("judge {other:?}: expected safety or http")),
        }
        if !matches!(self.select_by.as_str(), "reward" | "ade") {
            return bad("select_by must be reward or ade");
        }
        if self.eval_every == 0 || self.save_every == 0 || self.eval_scenes == 0 {
            return bad("eval_every, eval_scenes and save_every must be positive");
        }
        Exploration::parse(&self.exploration, self.sde_noise_level)?;
        self.finetune_mode()?;
        Ok(())
    }

    pub fn finetune_mode(&self) -> Result<Finetune, String> {
        crate::config::finetune_mode(&self.finetune, self.lora_rank, self.lora_alpha)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    pub fn lr_at(&self, step: usize) -> f64 {
        crate::config::warmup_cosine(self.lr, self.warmup_steps, self.steps, self.final_lr_fraction, step)
    }

    /// The configured judge.
    pub fn make_judge(&self) -> Box<dyn Judge> {
        match self.judge.as_str() {
            "http" => {
                let key = std::env::var(&self.judge_api_key_env).ok().filter(|k| !k.is_empty());
                let mut j = HttpJudge::new(
                    &self.judge_url,
                    &self.judge_model,
                    key,
                    Duration::from_secs_f64(self.judge_timeout_s),
                    self.judge_retries,
                );
                j.backoff = Duration::from_millis(self.judge_backoff_ms);
                Box::new(j)
            }
            _ => Box::new(SafetyJudge { reward: RewardConfig::default() }),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct DpoSummary {
    pub steps: usize,
    pub pairs: usize,
    pub skipped: usize,
    pub best_step: Option<usize>,
    pub best_score: Option<f64>,
    pub wall_s: f64,
}

/// A judged preference: the scene's row in the step's batch, a⁺, a⁻.
type Pair = (usize, Candidate, Candidate);

struct DpoTrainer {
    cfg: DpoConfig,
    model: Pi05,
    reference: Pi05,
    norm: ModelNorm,
    train: Vec<LoadedSample>,
    val: Vec<EvalClip>,
    device: Device,
    inner: Device,
    judge: Box<dyn Judge>,
    cache: JudgeCache,
    dir: PathBuf,
}

impl DpoTrainer {
    fn scenes(&self, step: usize) -> Result<(Vec<usize>, HostBatch)> {
        let cfg = &self.cfg;
        let idx = batch_indices(self.train.len(), cfg.scenes_per_step, cfg.seed ^ 0x0064_706f, step);
        let opts = BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta));
        let mut rng = step_rng(cfg.seed, SCENE_STREAM, step as u64);
        let host = assemble(&self.train, &idx, &self.model.cfg, &self.norm, &BuiltinVocab::new(), &opts, &mut rng)?;
        Ok((idx, host))
    }

    /// Judged pairs of step `step`: `(scene row, a⁺, a⁻)`, and the number of skipped scenes.
    fn pairs(&mut self, step: usize, idx: &[usize], host: &HostBatch) -> Result<(Vec<Pair>, usize)> {
        let cfg = self.cfg.clone();
        let (h, d) = (self.model.cfg.action_horizon, self.model.cfg.action_dim);
        let k = cfg.candidates;
        let obs = host.observation(&self.inner);
        let reference = self.reference.valid();
        let mut rng = step_rng(cfg.seed, CANDIDATE_STREAM, step as u64);
        let noise: Vec<f32> = (0..idx.len() * k * h * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let exploration = Exploration::parse(&cfg.exploration, cfg.sde_noise_level).map_err(anyhow::Error::msg)?;
        let flat = sample_group(&reference, &obs, k, noise, exploration, &mut rng)?;
        let (mut pairs, mut skipped) = (Vec::new(), 0);
        let judge_name = self.judge.name();
        for (j, &i) in idx.iter().enumerate() {
            let sample = &self.train[i].sample;
            let rows = &flat[j * k * h * d..(j + 1) * k * h * d];
            let cands = score_candidates(sample, host.commands[j], rows, &self.norm, h, &RewardConfig::default())?;
            let key = JudgeCache::key(&judge_name, &sample.clip_id, &cands);
            let verdict = match self.cache.get(&key) {
                Some(v) => v.clone(),
                None => {
                    let png = if self.judge.needs_image() {
                        let renders = self.dir.join("renders");
                        std::fs::create_dir_all(&renders)?;
                        let path = renders.join(format!("step{step:05}-{}.png", sample.clip_id));
                        let trajs: Vec<_> = cands.iter().map(|c| c.trajectory.clone()).collect();
                        pidrive_viz::render_candidates(sample, &trajs, &path)?;
                        std::fs::read(&path)?
                    } else {
                        Vec::new()
                    };
                    let v = self.judge.judge(&JudgeScene { sample, candidates: &cands, image_png: &png });
                    if self.judge.cacheable(&v) {
                        self.cache.put(key, &sample.clip_id, v.clone()).context("writing the judge cache")?;
                    }
                    v
                }
            };
            match verdict {
                Verdict::Pair { preferred, rejected, .. } if preferred < k && rejected < k && preferred != rejected => {
                    pairs.push((j, cands[preferred].clone(), cands[rejected].clone()));
                }
                Verdict::Pair { preferred, rejected, .. } => {
                    skipped += 1;
                    log_skip(&self.dir, step, &sample.clip_id, &format!("invalid pair ({preferred}, {rejected})"))?;
                }
                Verdict::Skip { reason } => {
                    skipped += 1;
                    log_skip(&self.dir, step, &sample.clip_id, &reason)?;
                }
            }
        }
        Ok((pairs, skipped))
    }

    fn step(&mut self, step: usize, optim: &mut burn::optim::ModuleOptimizer) -> Result<Vec<(String, f64)>> {
        let cfg = self.cfg.clone();
        let (h, d) = (self.model.cfg.action_horizon, self.model.cfg.action_dim);
        let (idx, host) = self.scenes(step)?;
        let t0 = Instant::now();
        let (pairs, skipped) = self.pairs(step, &idx, &host)?;
        let judge_s = t0.elapsed().as_secs_f64();
        let mut m = vec![
            ("judge/pairs".to_string(), pairs.len() as f64),
            ("judge/skipped".to_string(), skipped as f64),
            ("judge_s".to_string(), judge_s),
        ];
        if pairs.is_empty() {
            return Ok(m);
        }
        let p = pairs.len();
        // a⁺ and a⁻ of pair i are candidates 2i and 2i + 1 with the same draws.
        let scene_of: Vec<usize> = pairs.iter().flat_map(|(s, _, _)| [*s, *s]).collect();
        let actions: Vec<f32> =
            pairs.iter().flat_map(|(_, a, b)| a.normalised.iter().chain(&b.normalised).copied()).collect();
        let one = FlowDraws::sample(
            p,
            cfg.flow_draws,
            h * d,
            (cfg.time_beta_alpha, cfg.time_beta_beta),
            &mut step_rng(cfg.seed, DRAW_STREAM, step as u64),
        )?;
        let per = cfg.flow_draws * h * d;
        let draws = FlowDraws {
            noise: one.noise.chunks(per).flat_map(|c| c.iter().chain(c).copied()).collect(),
            t: one.t.chunks(cfg.flow_draws).flat_map(|c| c.iter().chain(c).copied()).collect(),
            k: cfg.flow_draws,
        };
        let obs = host.observation(&self.device);
        let ref_l = surrogate(&self.reference, &obs, &scene_of, &actions, &draws, None).loss.reshape([p, 2]);
        let pol_l = surrogate(&self.model, &obs, &scene_of, &actions, &draws, None).loss.reshape([p, 2]);
        let split = |t: Tensor<2>| {
            let pos = t.clone().slice([0..p, 0..1]).reshape([p]);
            let neg = t.slice([0..p, 1..2]).reshape([p]);
            (pos, neg)
        };
        let (pos_pol, neg_pol) = split(pol_l);
        let (pos_ref, neg_ref) = split(ref_l);
        let delta_pol = neg_pol.clone() - pos_pol.clone();
        let delta_ref = neg_ref.clone() - pos_ref.clone();
        let margin = delta_pol - delta_ref;
        // −log σ(βx) = softplus(−βx), written stably.
        let z = margin.clone().mul_scalar(-cfg.beta);
        let dpo = (z.clone().clamp_min(0.0) + (z.abs().neg().exp() + 1.0).log()).mean();
        // The anchor: the GT chunks of the scenes on their own draws.
        let gt_draws = FlowDraws::sample(
            idx.len(),
            cfg.flow_draws,
            h * d,
            (cfg.time_beta_alpha, cfg.time_beta_beta),
            &mut step_rng(cfg.seed, ANCHOR_STREAM, step as u64),
        )?;
        let anchor = surrogate(&self.model, &obs, &(0..idx.len()).collect::<Vec<_>>(), &host.actions, &gt_draws, None)
            .loss
            .mean();
        let scalar = |t: Tensor<1>| t.into_scalar::<f32>() as f64;
        let values = [
            ("dpo/loss", scalar(dpo.clone())),
            ("dpo/margin", scalar(margin.clone().mean())),
            ("dpo/accuracy", scalar(margin.greater_elem(0.0).float().mean())),
            ("lfm/pos_policy", scalar(pos_pol.mean())),
            ("lfm/neg_policy", scalar(neg_pol.mean())),
            ("lfm/pos_ref", scalar(pos_ref.mean())),
            ("lfm/neg_ref", scalar(neg_ref.mean())),
            ("anchor/loss", scalar(anchor.clone())),
        ];
        let loss = dpo + anchor.mul_scalar(cfg.anchor_lambda);
        let loss_value = scalar(loss.clone());
        if let Some((k, v)) = values.iter().find(|(_, v)| !v.is_finite()) {
            bail!("step {step}: {k} is {v}");
        }
        if !loss_value.is_finite() {
            bail!("step {step}: the DPO loss is {loss_value}");
        }
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.model);
        let gn = clip_grad_norm(&self.model, &mut grads, cfg.grad_clip_norm);
        if !gn.is_finite() {
            bail!("step {step}: the gradient norm is {gn}");
        }
        let lr = cfg.lr_at(step);
        self.model = optim.step(lr, self.model.clone(), grads);
        m.extend(values.iter().map(|(k, v)| (k.to_string(), *v)));
        m.push(("train/loss".into(), loss_value));
        m.push(("train/grad_norm".into(), gn));
        m.push(("train/lr".into(), lr));
        m.push(("train/update_scenes_per_s".into(), idx.len() as f64 / (t0.elapsed().as_secs_f64() - judge_s)));
        Ok(m)
    }
}

fn log_skip(dir: &Path, step: usize, clip: &str, reason: &str) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("judge_skips.jsonl"))?;
    writeln!(f, "{}", serde_json::json!({"step": step, "clip_id": clip, "reason": reason}))?;
    Ok(())
}

/// Runs (or resumes) DPO into `run`; `stop_after` ends early after that many steps (tests).
pub fn train(
    cfg: &DpoConfig,
    run: &Path,
    resume: bool,
    stop_after: Option<usize>,
    show_progress: bool,
) -> Result<DpoSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    let inner = crate::config::single_device(&cfg.device).map_err(anyhow::Error::msg)?;
    let device = inner.clone().autodiff();
    let init = load_policy(&cfg.init, &device).with_context(|| format!("DPO init {}", cfg.init.display()))?;
    let reference = load_policy(&cfg.init, &device)?.model.no_grad();
    let model = init.model.prepare_finetune(&cfg.finetune_mode().map_err(anyhow::Error::msg)?, cfg.seed);
    let size = model.cfg.vision.image_size;
    let train_data = load_split(&cfg.data, "train", size, None)?;
    let val = load_split(&cfg.data, "val", size, Some(cfg.eval_scenes))?
        .into_iter()
        .map(|p| EvalClip { sample: p.sample, rgb: p.rgb, prev_rgb: p.prev_rgb })
        .collect();
    let mut r = DpoTrainer {
        cfg: cfg.clone(),
        model,
        reference,
        norm: init.norm,
        train: train_data,
        val,
        device,
        inner,
        judge: cfg.make_judge(),
        cache: JudgeCache::open(&run.join("judge_cache.jsonl"))?,
        dir: run.to_path_buf(),
    };
    let mut optim = optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay);
    let mut state = PostState { step: 0, best_score: None, best_step: None };
    let metrics = run.join("metrics.jsonl");
    if resume && let Some(dir) = checkpoint::latest(run)? {
        (r.model, optim, state) = checkpoint::restore(&dir, cfg, r.model.clone(), optim)?;
        truncate_metrics(&metrics, state.step)?;
        // Skips of steps after the checkpoint are logged again when those steps re-run (their
        // `step` field is 0-based: the step being run).
        checkpoint::retain_steps(&run.join("judge_skips.jsonl"), |s| s < state.step)?;
    } else {
        let _ = std::fs::remove_file(&metrics);
        let _ = std::fs::remove_file(run.join("judge_skips.jsonl"));
        let e = evaluate_model(&r.model, &r.norm, &r.val, cfg.seed, &r.inner)?;
        append_jsonl(&metrics, &eval_json(0, &e))?;
    }
    std::fs::write(run.join("config.toml"), cfg.to_toml())?;
    std::fs::write(run.join("norm_stats.json"), serde_json::to_string_pretty(&r.norm)?)?;
    let end = stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = if show_progress {
        crate::progress::bar(cfg.steps as u64, "dpo", "steps", "margin")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(state.step as u64);
    let (mut pairs, mut skipped) = (0usize, 0usize);
    let toml_text = cfg.to_toml();
    while state.step < end {
        let step = state.step;
        let m = r
            .step(step, &mut optim)
            .with_context(|| format!("DPO stopped; the last good checkpoint is kept under {}", run.display()))?;
        state.step = step + 1;
        let get = |k: &str| m.iter().find(|(n, _)| n == k).map(|(_, v)| *v);
        pairs += get("judge/pairs").unwrap_or(0.0) as usize;
        skipped += get("judge/skipped").unwrap_or(0.0) as usize;
        let mut line = serde_json::Map::new();
        line.insert("step".into(), state.step.into());
        for (k, v) in &m {
            line.insert(k.clone(), serde_json::json!(v));
        }
        append_jsonl(&metrics, &serde_json::Value::Object(line))?;
        bar.set_position(state.step as u64);
        bar.set_message(format!("{:.4}", get("dpo/margin").unwrap_or(f64::NAN)));
        let mut improved = false;
        if state.step.is_multiple_of(cfg.eval_every) || state.step == cfg.steps {
            let e = evaluate_model(&r.model, &r.norm, &r.val, cfg.seed, &r.inner)?;
            append_jsonl(&metrics, &eval_json(state.step, &e))?;
            let score = if cfg.select_by == "ade" { e.ade_mean } else { -e.reward };
            if state.best_score.is_none_or(|b| score < b) {
                state.best_score = Some(score);
                state.best_step = Some(state.step);
                improved = true;
            }
        }
        if state.step.is_multiple_of(cfg.save_every) || state.step == end || improved {
            let dir = checkpoint::save(run, &r.model, &optim, state.step, &state, &toml_text, &r.norm)?;
            if improved {
                checkpoint::mark_best(run, &dir)?;
            }
        }
    }
    bar.finish();
    Ok(DpoSummary {
        steps: state.step,
        pairs,
        skipped,
        best_step: state.best_step,
        best_score: state.best_score,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
