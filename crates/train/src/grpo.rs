//! Flow-GRPO post-training (paper §3.2.1, DESIGN.md §5.2).
//!
//! One step:
//! 1. `scenes_per_step` training scenes (seeded order, as BC); `group_size` candidates each from
//!    the current policy θ_old (see `rollout` for how exploration enters).
//! 2. Each candidate is integrated through the unicycle model and scored by the core's reward
//!    (R = 0.5·R_drive + 0.3·R_cmd + 0.2·R_ref); every term is logged.
//! 3. Advantages are standardised within each scene's group.
//! 4. K flow draws (t, ε) per candidate, fixed for the step. θ_old's and the frozen BC
//!    reference's surrogate are evaluated once on them; then `epochs` updates of
//!    −mean(min(r·A, clip(r)·A)) + β·KL, with r = exp(L_FM^old − L_FM^θ) on the same draws.
//!
//! KL estimators (`kl_estimator`): `velocity` (default) is the mean squared difference of the
//! predicted velocity fields of θ and the reference on the draws — Flow-GRPO's KL between the
//! Gaussian SDE steps up to a time-dependent weight; non-negative, zero exactly at the
//! reference. `k3` is Schulman's k3 on the surrogate log-ratio ρ = L_FM^θ − L_FM^ref:
//! exp(ρ) − 1 − ρ.
//!
//! Randomness is a function of (seed, step), the optimiser and the model are checkpointed, so
//! `--resume` continues exactly. A non-finite reward, ratio or loss stops the run and keeps the
//! last good checkpoint.

use crate::checkpoint::{self, PostState};
use crate::config::layered;
use crate::data::{BatchOptions, HostBatch, LoadedSample, assemble, batch_indices, load_split, step_rng};
use crate::optim::{clip_grad_norm, optimizer_with};
use crate::rollout::{
    Candidate, Exploration, FlowDraws, clipped_objective, eval_json, evaluate_model, group_advantages, sample_group,
    score_candidates, surrogate,
};
use crate::runlog::{append_jsonl, truncate_metrics};
use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use indicatif::ProgressBar;
use pidrive_core::reward::RewardConfig;
use pidrive_eval::EvalClip;
use pidrive_eval::closed_loop::Route;
use pidrive_model::Pi05;
use pidrive_model::finetune::Finetune;
use pidrive_model::policy::{ModelNorm, load_policy};
use pidrive_model::prompt::BuiltinVocab;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Streams of `data::step_rng`.
const SCENE_STREAM: u64 = 10;
const ROLLOUT_STREAM: u64 = 11;
const DRAW_STREAM: u64 = 12;
const ANCHOR_STREAM: u64 = 16;

/// Every hyper-parameter of a GRPO run (`config.toml`). Defaults are the paper's where it states
/// them (G = 8, weights 0.5/0.3/0.2, R_ref clip −3) and our tuning for the `tiny` preset
/// elsewhere.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrpoConfig {
    /// The data set (`pidrive synth` / `pidrive import pai`).
    pub data: PathBuf,
    /// The BC checkpoint (or run) to start from; it is also the frozen KL reference.
    pub init: PathBuf,
    pub seed: u64,
    /// Rollout-and-update iterations.
    pub steps: usize,
    pub scenes_per_step: usize,
    /// G: candidates per scene.
    pub group_size: usize,
    /// K: flow draws (t, ε) per candidate for the surrogate.
    pub flow_draws: usize,
    /// Optimisation epochs per batch of rollouts.
    pub epochs: usize,
    /// PPO clip range ε.
    pub clip_eps: f64,
    /// s in log r = s·(L_FM^old − L_FM^θ). The flow loss is a mean over the chunk's H·D
    /// elements, so at s = 1 (the default) a chunk's log-ratio is a per-element mean and the
    /// clip seldom binds; s = H·D makes it the sum over the chunk, as a Gaussian log-likelihood
    /// of the whole chunk would be (DESIGN.md §5.2).
    pub log_ratio_scale: f64,
    /// β of the KL penalty.
    pub kl_beta: f64,
    /// The surrogate's flow-loss weight on the curvature channel, as BC's key of the same name;
    /// 0 (the default): the init's own (its checkpoint's `config.toml`, else 1), so the ratio is
    /// built from the loss the policy was trained with.
    pub curvature_loss_weight: f64,
    /// `velocity` or `k3`.
    pub kl_estimator: String,
    /// `ode` (initial noise only) or `sde` (Flow-GRPO's stochastic Euler steps).
    pub exploration: String,
    /// Flow-GRPO's noise level a (σ_t = a·√(t/(1−t))), for `sde`.
    pub sde_noise_level: f64,
    /// ε of the advantage's std.
    pub adv_eps: f64,
    /// Fraction of rollout prompts whose command is replaced by `drive` (R_cmd is then 1).
    pub command_dropout: f64,
    pub lr: f64,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip_norm: f64,
    /// `full`, `lora` or `expert_only`.
    pub finetune: String,
    pub lora_rank: usize,
    pub lora_alpha: f64,
    /// Reward weights and the R_ref clip (m).
    pub w_drive: f64,
    pub w_cmd: f64,
    pub w_ref: f64,
    pub ref_clip_m: f64,
    pub time_beta_alpha: f64,
    pub time_beta_beta: f64,
    pub eval_every: usize,
    /// Validation scenes scored (one fixed-seed sample each) at every evaluation.
    pub eval_scenes: usize,
    pub save_every: usize,
    /// Which eval metric picks `best/`: `reward` (higher) or `ade` (lower).
    pub select_by: String,
    /// Where it runs: `cpu`, `cuda` or `cuda:N` (`pidrive_model::DeviceSpec`; CUDA needs a build
    /// with `--features cuda`).
    #[serde(default = "crate::config::cpu")]
    pub device: String,
    /// `open_loop` (the paper's: chunks scored against recorded clips) or `closed_loop` (returns
    /// from the policy's own drives on training routes, `grpo_closed`). The keys below are the
    /// closed loop's; `data`, `scenes_per_step`, the reward weights, `eval_scenes` and
    /// `select_by` are the open loop's.
    pub mode: String,
    /// Training routes per step, each driven `group_size` times.
    pub routes_per_step: usize,
    /// The pool of training routes the steps draw from.
    pub cl_route_pool: usize,
    /// The deployed policy's sampling temperature, and the exploration added to it in rollouts.
    pub cl_drive_noise_scale: f64,
    pub cl_exploration_sigma: f64,
    /// Replanning rate (Hz) and the expert's drive that sets each route's goal (s), as
    /// `pidrive drive`'s `--rate` and `--duration`.
    pub cl_rate_hz: f64,
    pub cl_duration_s: f64,
    /// Decisions (with a non-zero advantage) per update, drawn from all rollouts of the step.
    pub decisions_per_update: usize,
    /// The return's weights (`grpo_closed::rollout_return`).
    pub cl_w_progress: f64,
    pub cl_w_wrong_lane: f64,
    pub cl_w_comfort: f64,
    pub cl_penalty_collision: f64,
    pub cl_penalty_off_road: f64,
    pub cl_penalty_deviation: f64,
    /// Validation routes driven at every evaluation (their strict score picks `best/`), and
    /// the seed of their route seeds.
    pub cl_val_routes: usize,
    pub cl_val_route_seed: u64,
    /// How a decision gets its advantage: `trajectory` (every decision of a rollout shares the
    /// rollout's) or `branch` (branched rollouts: `group_size` copies of the deployed policy's
    /// drive part at one decision, explore there, and its advantage is theirs; `grpo_closed`).
    pub cl_advantage: String,
    /// `branch`: decisions branched per route, each copy's exploring chunk executed for
    /// `cl_branch_hold_s` without replanning, and the copies' drive after the branch (s; 0:
    /// to the route's end). A horizon short of the end is biased: a manoeuvre that costs
    /// progress now and pays later (a lane change, a turn) looks worse than putting it off.
    pub cl_branches_per_route: usize,
    pub cl_branch_hold_s: f64,
    pub cl_branch_horizon_s: f64,
    /// `branch`: where a trunk ended in an infraction (a collision, leaving the road or the
    /// route), its branches fall in its last this many seconds, the decisions that led there,
    /// instead of across the whole drive (0: off, every trunk branches across its drive).
    pub cl_branch_before_failure_s: f64,
    /// Train only the decisions that did better than their group (A > 0): the update pulls
    /// the policy towards its better explorations and never pushes away from the worse ones.
    pub cl_positive_advantages_only: bool,
    /// λ of an imitation anchor: every update epoch adds λ·L_FM on `cl_bc_batch` clips of
    /// `data`'s training split (the channel weights as the surrogate's), so the kinds of route a
    /// step does not drive are held where the init had them. 0: no anchor, and `data` unread.
    pub cl_bc_weight: f64,
    pub cl_bc_batch: usize,
}

impl Default for GrpoConfig {
    fn default() -> Self {
        Self {
            data: PathBuf::from("runs/data"),
            init: PathBuf::from("runs/demo/bc"),
            device: crate::config::cpu(),
            seed: 0,
            steps: 60,
            scenes_per_step: 4,
            group_size: 8,
            flow_draws: 2,
            epochs: 2,
            clip_eps: 0.2,
            log_ratio_scale: 1.0,
            kl_beta: 0.05,
            curvature_loss_weight: 0.0,
            kl_estimator: "velocity".into(),
            exploration: "ode".into(),
            sde_noise_level: 0.7,
            adv_eps: 1e-4,
            command_dropout: 0.0,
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
            w_drive: 0.5,
            w_cmd: 0.3,
            w_ref: 0.2,
            ref_clip_m: 3.0,
            time_beta_alpha: 1.5,
            time_beta_beta: 1.0,
            eval_every: 25,
            eval_scenes: 64,
            save_every: 50,
            select_by: "reward".into(),
            mode: "open_loop".into(),
            routes_per_step: 2,
            cl_route_pool: 64,
            cl_drive_noise_scale: 0.0,
            cl_exploration_sigma: 0.5,
            cl_rate_hz: 10.0,
            cl_duration_s: 12.0,
            decisions_per_update: 32,
            cl_w_progress: 1.0,
            cl_w_wrong_lane: 0.5,
            cl_w_comfort: 0.1,
            cl_penalty_collision: 1.0,
            cl_penalty_off_road: 1.0,
            cl_penalty_deviation: 0.5,
            cl_val_routes: 18,
            cl_val_route_seed: 0,
            cl_advantage: "trajectory".into(),
            cl_branches_per_route: 4,
            cl_branch_hold_s: 1.0,
            cl_branch_horizon_s: 0.0,
            cl_branch_before_failure_s: 0.0,
            cl_positive_advantages_only: false,
            cl_bc_weight: 0.0,
            cl_bc_batch: 8,
        }
    }
}

impl GrpoConfig {
    /// Defaults, then an optional TOML file, then `key=value` overrides.
    pub fn resolve(file: Option<&Path>, sets: &[String]) -> Result<Self, String> {
        let cfg: Self = layered(&Self::default(), file, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        crate::config::single_device(&self.device)?;
        let bad = |m: &str| Err(m.to_string());
        if self.steps == 0 || self.scenes_per_step == 0 || self.flow_draws == 0 || self.epochs == 0 {
            return bad("steps, scenes_per_step, flow_draws and epochs must be positive");
        }
        if self.group_size < 2 {
            return bad("group_size must be at least 2 (advantages are relative to the group)");
        }
        crate::config::optimiser_ranges(
            self.lr,
            self.beta1,
            self.beta2,
            self.weight_decay,
            self.grad_clip_norm,
            self.final_lr_fraction,
        )?;
        pidrive_core::range::check_all(&[
            ("clip_eps", self.clip_eps, pidrive_core::range::Range::open(0.0, 1.0)),
            ("log_ratio_scale", self.log_ratio_scale, pidrive_core::range::Range::POSITIVE),
            ("sde_noise_level", self.sde_noise_level, pidrive_core::range::Range::NON_NEGATIVE),
            ("curvature_loss_weight", self.curvature_loss_weight, pidrive_core::range::Range::closed(0.0, 1e3)),
            ("time_beta_alpha", self.time_beta_alpha, pidrive_core::range::Range::POSITIVE),
            ("time_beta_beta", self.time_beta_beta, pidrive_core::range::Range::POSITIVE),
        ])?;
        if ![self.w_drive, self.w_cmd, self.w_ref, self.ref_clip_m, self.kl_beta].iter().all(|v| v.is_finite()) {
            return bad("reward weights, ref_clip_m and kl_beta must be finite");
        }
        if self.kl_beta < 0.0 || self.adv_eps <= 0.0 {
            return bad("kl_beta must be ≥ 0 and adv_eps > 0");
        }
        if !matches!(self.kl_estimator.as_str(), "velocity" | "k3") {
            return bad("kl_estimator must be velocity or k3");
        }
        if !matches!(self.select_by.as_str(), "reward" | "ade") {
            return bad("select_by must be reward or ade");
        }
        if !(0.0..=1.0).contains(&self.command_dropout) || !(0.0..=1.0).contains(&self.final_lr_fraction) {
            return bad("command_dropout and final_lr_fraction must be in [0, 1]");
        }
        if self.eval_every == 0 || self.save_every == 0 || self.eval_scenes == 0 {
            return bad("eval_every, eval_scenes and save_every must be positive");
        }
        self.exploration()?;
        self.finetune_mode()?;
        self.validate_closed_loop()
    }

    /// Whether the run drives (`mode = "closed_loop"`).
    pub fn closed_loop(&self) -> bool {
        self.mode == "closed_loop"
    }

    fn validate_closed_loop(&self) -> Result<(), String> {
        use pidrive_core::range::{Range, check_all, check_count};
        if !matches!(self.mode.as_str(), "open_loop" | "closed_loop") {
            return Err(format!("mode {:?}: expected open_loop or closed_loop", self.mode));
        }
        check_count("cl_route_pool", self.cl_route_pool, 1, 100_000)?;
        check_count("routes_per_step", self.routes_per_step, 1, self.cl_route_pool)?;
        check_count("decisions_per_update", self.decisions_per_update, 1, 100_000)?;
        check_count("cl_val_routes", self.cl_val_routes, 1, 100_000)?;
        if !matches!(self.cl_advantage.as_str(), "trajectory" | "branch") {
            return Err(format!("cl_advantage {:?}: expected trajectory or branch", self.cl_advantage));
        }
        check_count("cl_branches_per_route", self.cl_branches_per_route, 1, 1_000)?;
        check_count("cl_bc_batch", self.cl_bc_batch, 1, 10_000)?;
        if self.cl_branch_horizon_s > 0.0 && self.cl_branch_hold_s > self.cl_branch_horizon_s {
            return Err("cl_branch_hold_s must not exceed cl_branch_horizon_s".into());
        }
        check_all(&[
            ("cl_branch_hold_s", self.cl_branch_hold_s, Range { lo: 0.0, lo_open: true, hi: 60.0, hi_open: false }),
            ("cl_branch_horizon_s", self.cl_branch_horizon_s, Range::closed(0.0, 600.0)),
            ("cl_branch_before_failure_s", self.cl_branch_before_failure_s, Range::closed(0.0, 600.0)),
            ("cl_bc_weight", self.cl_bc_weight, Range::closed(0.0, 1e3)),
            ("cl_drive_noise_scale", self.cl_drive_noise_scale, Range::closed(0.0, 10.0)),
            ("cl_exploration_sigma", self.cl_exploration_sigma, Range::closed(0.0, 10.0)),
            ("cl_rate_hz", self.cl_rate_hz, Range { lo: 0.0, lo_open: true, hi: 10.0, hi_open: false }),
            ("cl_duration_s", self.cl_duration_s, Range { lo: 0.0, lo_open: true, hi: 600.0, hi_open: false }),
            ("cl_w_progress", self.cl_w_progress, Range::NON_NEGATIVE),
            ("cl_w_wrong_lane", self.cl_w_wrong_lane, Range::NON_NEGATIVE),
            ("cl_w_comfort", self.cl_w_comfort, Range::NON_NEGATIVE),
            ("cl_penalty_collision", self.cl_penalty_collision, Range::NON_NEGATIVE),
            ("cl_penalty_off_road", self.cl_penalty_off_road, Range::NON_NEGATIVE),
            ("cl_penalty_deviation", self.cl_penalty_deviation, Range::NON_NEGATIVE),
        ])
    }

    pub fn exploration(&self) -> Result<Exploration, String> {
        Exploration::parse(&self.exploration, self.sde_noise_level)
    }

    pub fn finetune_mode(&self) -> Result<Finetune, String> {
        crate::config::finetune_mode(&self.finetune, self.lora_rank, self.lora_alpha)
    }

    pub fn reward(&self) -> RewardConfig {
        RewardConfig {
            w_drive: self.w_drive,
            w_cmd: self.w_cmd,
            w_ref: self.w_ref,
            ref_clip_m: self.ref_clip_m,
            ..RewardConfig::default()
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Warm-up, then cosine decay (as BC).
    pub fn lr_at(&self, step: usize) -> f64 {
        crate::config::warmup_cosine(self.lr, self.warmup_steps, self.steps, self.final_lr_fraction, step)
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct GrpoSummary {
    pub steps: usize,
    pub final_reward: f64,
    pub best_step: Option<usize>,
    pub best_score: Option<f64>,
    pub wall_s: f64,
}

/// What one step measured (`metrics.jsonl`).
#[derive(Clone, Debug, Default)]
pub struct StepMetrics {
    pub entries: Vec<(String, f64)>,
}

impl StepMetrics {
    pub(crate) fn push(&mut self, key: &str, value: f64) {
        self.entries.push((key.to_string(), value));
    }

    pub fn get(&self, key: &str) -> Option<f64> {
        self.entries.iter().find(|(k, _)| k == key).map(|(_, v)| *v)
    }

    fn json(&self, step: usize) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("step".into(), step.into());
        for (k, v) in &self.entries {
            m.insert(k.clone(), serde_json::json!(v));
        }
        serde_json::Value::Object(m)
    }
}

/// The models and data of a run.
pub struct GrpoTrainer {
    pub cfg: GrpoConfig,
    /// The trained policy (autodiff device).
    pub model: Pi05,
    /// The frozen BC reference (same device, no gradients: the same kernels as the trained
    /// model, so the KL is exactly zero at the reference).
    pub reference: Pi05,
    pub norm: ModelNorm,
    pub train: Vec<LoadedSample>,
    pub val: Vec<EvalClip>,
    /// Closed loop: the training route pool and the validation routes (empty in open loop,
    /// where `train` and `val` are the clips).
    pub routes: Vec<Route>,
    pub val_routes: Vec<Route>,
    pub device: Device,
    pub inner: Device,
    /// The surrogate's per-channel flow-loss weights (`curvature_loss_weight` resolved).
    pub channel_weights: Option<[f32; 2]>,
}

/// The curvature weight the surrogate uses: `configured`, or with 0 the init checkpoint's own
/// training key (BC and DAgger write it to `config.toml`), else 1.
pub fn resolve_curvature_weight(configured: f64, init: &Path) -> Result<f64> {
    if configured > 0.0 {
        return Ok(configured);
    }
    let dir = checkpoint::resolve(init)?;
    let Ok(text) = std::fs::read_to_string(dir.join("config.toml")) else { return Ok(1.0) };
    let table: toml::Table = text.parse().with_context(|| format!("{}/config.toml", dir.display()))?;
    Ok(table
        .get("curvature_loss_weight")
        .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
        .unwrap_or(1.0))
}

impl GrpoTrainer {
    pub fn new(cfg: &GrpoConfig) -> Result<Self> {
        let inner = crate::config::single_device(&cfg.device).map_err(anyhow::Error::msg)?;
        let device = inner.clone().autodiff();
        let init = load_policy(&cfg.init, &device).with_context(|| format!("GRPO init {}", cfg.init.display()))?;
        let reference = load_policy(&cfg.init, &device)?.model.no_grad();
        let mode = cfg.finetune_mode().map_err(anyhow::Error::msg)?;
        let model = init.model.prepare_finetune(&mode, cfg.seed);
        let size = model.cfg.vision.image_size;
        anyhow::ensure!(
            model.cfg.vocab_size >= BuiltinVocab::SIZE,
            "the init model's vocabulary ({}) is smaller than the built-in one",
            model.cfg.vocab_size
        );
        let (mut train, mut val, mut routes, mut val_routes) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if cfg.closed_loop() {
            routes = cfg.training_routes();
            val_routes = cfg.validation_routes();
            if cfg.cl_bc_weight > 0.0 {
                train = load_split(&cfg.data, "train", size, None).context("the imitation anchor's data")?;
            }
        } else {
            train = load_split(&cfg.data, "train", size, None)?;
            val = load_split(&cfg.data, "val", size, Some(cfg.eval_scenes))?
                .into_iter()
                .map(|p| EvalClip { sample: p.sample, rgb: p.rgb, prev_rgb: p.prev_rgb })
                .collect();
        }
        let weight = resolve_curvature_weight(cfg.curvature_loss_weight, &cfg.init)?;
        let channel_weights = crate::config::channel_weights(weight);
        Ok(Self {
            cfg: cfg.clone(),
            model,
            reference,
            norm: init.norm,
            train,
            val,
            routes,
            val_routes,
            device,
            inner,
            channel_weights,
        })
    }

    /// The host batch of step `step`'s scenes (commands possibly dropped to `drive`).
    fn scenes(&self, step: usize) -> Result<(Vec<usize>, HostBatch)> {
        let cfg = &self.cfg;
        let idx = batch_indices(self.train.len(), cfg.scenes_per_step, cfg.seed ^ 0x6772_706f, step);
        let opts = BatchOptions {
            command_dropout: cfg.command_dropout,
            ..BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta))
        };
        let mut rng = step_rng(cfg.seed, SCENE_STREAM, step as u64);
        let host = assemble(&self.train, &idx, &self.model.cfg, &self.norm, &BuiltinVocab::new(), &opts, &mut rng)?;
        Ok((idx, host))
    }

    /// Closed loop with `cl_bc_weight > 0`: step `step`'s imitation-anchor batch.
    fn anchor_batch(&self, step: usize) -> Result<Option<HostBatch>> {
        let cfg = &self.cfg;
        if !cfg.closed_loop() || cfg.cl_bc_weight == 0.0 {
            return Ok(None);
        }
        let idx = batch_indices(self.train.len(), cfg.cl_bc_batch, cfg.seed ^ 0x616e_6368, step);
        let opts = BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta));
        let mut rng = step_rng(cfg.seed, ANCHOR_STREAM, step as u64);
        let host = assemble(&self.train, &idx, &self.model.cfg, &self.norm, &BuiltinVocab::new(), &opts, &mut rng)?;
        Ok(Some(host))
    }

    /// One GRPO step on the current model; returns the updated model's metrics. `optim` is the
    /// run's optimiser.
    pub fn step(&mut self, step: usize, optim: &mut burn::optim::ModuleOptimizer) -> Result<StepMetrics> {
        if self.cfg.closed_loop() {
            return self.closed_loop_step(step, optim);
        }
        let cfg = self.cfg.clone();
        let mut m = StepMetrics::default();
        // 1–2. Rollouts from θ_old, scored.
        let t0 = Instant::now();
        let (idx, host) = self.scenes(step)?;
        let s = idx.len();
        let candidates = self.rollouts(step, &idx, &host)?;
        let rollout_s = t0.elapsed().as_secs_f64();
        let rewards: Vec<f64> = candidates.iter().map(|c| c.terms.total).collect();
        if let Some(bad) = rewards.iter().find(|r| !r.is_finite()) {
            bail!("step {step}: a reward is {bad}");
        }
        self.log_rollouts(&mut m, &idx, &candidates, &rewards);
        // 3. Advantages.
        let adv = group_advantages(&rewards, cfg.group_size, cfg.adv_eps);
        // 4–5. Draws, surrogates, clipped epochs.
        let t1 = Instant::now();
        let u = self.update(step, &host, &candidates, &adv, optim)?;
        let update_s = t1.elapsed().as_secs_f64();
        u.log(&mut m, cfg.epochs);
        m.push("train/rollout_scenes_per_s", s as f64 / rollout_s);
        m.push("train/update_scenes_per_s", s as f64 / update_s);
        Ok(m)
    }

    /// G candidates per scene sampled from θ_old (ODE or SDE exploration), each scored by the
    /// reward against its scene.
    fn rollouts(&self, step: usize, idx: &[usize], host: &HostBatch) -> Result<Vec<Candidate>> {
        let cfg = &self.cfg;
        let (h, d, g, s) = (self.model.cfg.action_horizon, self.model.cfg.action_dim, cfg.group_size, idx.len());
        let old = self.model.valid();
        let obs_inner = host.observation(&self.inner);
        let mut rng = step_rng(cfg.seed, ROLLOUT_STREAM, step as u64);
        let noise: Vec<f32> = (0..s * g * h * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let exploration = cfg.exploration().map_err(anyhow::Error::msg)?;
        let flat = sample_group(&old, &obs_inner, g, noise, exploration, &mut rng)?;
        let reward_cfg = cfg.reward();
        let mut candidates = Vec::with_capacity(s * g);
        for (j, &i) in idx.iter().enumerate() {
            let rows = &flat[j * g * h * d..(j + 1) * g * h * d];
            let sample = &self.train[i].sample;
            candidates.extend(score_candidates(sample, host.commands[j], rows, &self.norm, h, &reward_cfg)?);
        }
        Ok(candidates)
    }

    /// The rollouts' metrics: each reward term's mean, the within-group spread, the collision
    /// rate and the ADE to the recorded future.
    fn log_rollouts(&self, m: &mut StepMetrics, idx: &[usize], candidates: &[Candidate], rewards: &[f64]) {
        let (g, n) = (self.cfg.group_size, candidates.len() as f64);
        for (key, _) in candidates[0].terms.log_entries() {
            let mean = candidates
                .iter()
                .map(|c| c.terms.log_entries().iter().find(|(k, _)| *k == key).expect("same keys").1)
                .sum::<f64>()
                / n;
            m.push(key, mean);
        }
        m.push("reward/group_std", crate::rollout::mean_group_std(rewards, g));
        m.push("rollout/collision_rate", candidates.iter().filter(|c| c.terms.collision).count() as f64 / n);
        let ades: f64 = idx
            .iter()
            .enumerate()
            .flat_map(|(j, &i)| {
                let future = &self.train[i].sample.future;
                candidates[j * g..(j + 1) * g].iter().map(move |c| pidrive_core::metrics::ade(&c.trajectory, future))
            })
            .sum();
        m.push("rollout/ade", ades / n);
    }

    /// The policy update: shared (t, ε) draws per candidate, θ_old's and the reference's
    /// surrogates on them, then `epochs` of the clipped objective + β·KL.
    fn update(
        &mut self,
        step: usize,
        host: &HostBatch,
        candidates: &[Candidate],
        adv: &[f64],
        optim: &mut burn::optim::ModuleOptimizer,
    ) -> Result<UpdateStats> {
        let g = self.cfg.group_size;
        let s = candidates.len() / g;
        let scene_of: Vec<usize> = (0..s).flat_map(|j| std::iter::repeat_n(j, g)).collect();
        let actions: Vec<f32> = candidates.iter().flat_map(|c| c.normalised.iter().copied()).collect();
        self.update_on(step, &host.observation(&self.device), &scene_of, &actions, adv, optim)
    }

    /// The imitation anchor's loss: the flow loss of the anchor batch's recorded chunks on the
    /// batch's own (t, ε) draw (one draw: `batch_loss_parts` takes nothing from its generator),
    /// the channels weighted as the surrogate's.
    fn anchor_loss(&self, host: &HostBatch, step: usize, w: Option<&[f32]>) -> Result<Tensor<1>> {
        let cfg = &self.cfg;
        let mut rng = step_rng(cfg.seed, ANCHOR_STREAM, step as u64);
        let parts = crate::bc::LossParts { meta: false, prefix: false };
        let time_beta = (cfg.time_beta_alpha, cfg.time_beta_beta);
        Ok(crate::bc::batch_loss_parts(&self.model, host, 1, parts, time_beta, w, &mut rng, &self.device)?.flow)
    }

    /// The update on given candidates: `actions` (`C·H·D`, normalised) against observation rows
    /// `scene_of`, with advantages `adv`; shared (t, ε) draws, θ_old's and the reference's
    /// surrogates on them, then `epochs` of the clipped objective + β·KL (+ λ·the imitation
    /// anchor, `cl_bc_weight`).
    pub(crate) fn update_on(
        &mut self,
        step: usize,
        obs: &pidrive_model::Observation,
        scene_of: &[usize],
        actions: &[f32],
        adv: &[f64],
        optim: &mut burn::optim::ModuleOptimizer,
    ) -> Result<UpdateStats> {
        let cfg = self.cfg.clone();
        let (h, d) = (self.model.cfg.action_horizon, self.model.cfg.action_dim);
        let draws = FlowDraws::sample(
            scene_of.len(),
            cfg.flow_draws,
            h * d,
            (cfg.time_beta_alpha, cfg.time_beta_beta),
            &mut step_rng(cfg.seed, DRAW_STREAM, step as u64),
        )?;
        let (scene_of, actions) = (scene_of.to_vec(), actions.to_vec());
        // θ_old's surrogate through the same kernels as the update's (a frozen copy on the
        // autodiff device), so the first epoch's ratio is exactly 1.
        let w = self.channel_weights.as_ref().map(|w| w.as_slice());
        let old_sur = surrogate(&self.model.clone().no_grad(), obs, &scene_of, &actions, &draws, w);
        let ref_sur = surrogate(&self.reference, obs, &scene_of, &actions, &draws, w);
        let (l_old, l_ref, v_ref) = (old_sur.loss, ref_sur.loss, ref_sur.velocity);
        let adv_t = Tensor::<1>::from_data(
            TensorData::new(adv.iter().map(|a| *a as f32).collect::<Vec<_>>(), [adv.len()]),
            &self.device,
        );
        let lr = cfg.lr_at(step);
        let mut u = UpdateStats { lr, ..Default::default() };
        let anchor = self.anchor_batch(step)?;
        for epoch in 0..cfg.epochs {
            let sur = surrogate(&self.model, obs, &scene_of, &actions, &draws, w);
            let log_ratio = (l_old.clone() - sur.loss.clone()).mul_scalar(cfg.log_ratio_scale);
            let lr_values: Vec<f32> = log_ratio.clone().try_into_vec_as()?;
            if let Some(bad) = lr_values.iter().find(|v| !v.is_finite()) {
                bail!("step {step} epoch {epoch}: a log-ratio is {bad}");
            }
            u.ratio_dev = u.ratio_dev.max(lr_values.iter().fold(0f64, |a, v| a.max(v.abs() as f64)));
            let (pg, clip_frac) = clipped_objective(log_ratio, adv_t.clone(), cfg.clip_eps);
            let kl = match cfg.kl_estimator.as_str() {
                "velocity" => (sur.velocity - v_ref.clone()).square().mean(),
                _ => {
                    let rho = sur.loss - l_ref.clone();
                    (rho.clone().exp() - rho - 1.0).mean()
                }
            };
            let kl_value = kl.clone().into_scalar::<f32>() as f64;
            let mut loss = pg + kl.mul_scalar(cfg.kl_beta);
            if let Some(host) = &anchor {
                let bc = self.anchor_loss(host, step, w)?;
                u.anchor_last = Some(bc.clone().into_scalar::<f32>() as f64);
                loss = loss + bc.mul_scalar(cfg.cl_bc_weight);
            }
            let loss_value = loss.clone().into_scalar::<f32>() as f64;
            if !loss_value.is_finite() || !kl_value.is_finite() {
                bail!("step {step} epoch {epoch}: the GRPO loss is {loss_value} (KL {kl_value})");
            }
            let mut grads = GradientsParams::from_grads(loss.backward(), &self.model);
            let gn = clip_grad_norm(&self.model, &mut grads, cfg.grad_clip_norm);
            if !gn.is_finite() {
                bail!("step {step} epoch {epoch}: the gradient norm is {gn}");
            }
            self.model = optim.step(lr, self.model.clone(), grads);
            if epoch == 0 {
                u.kl_first = kl_value;
            }
            u.clip_sum += clip_frac;
            u.grad_norm_sum += gn;
            u.loss_last = loss_value;
        }
        Ok(u)
    }

    /// Scores the current policy on the fixed validation scenes (one seeded sample each).
    pub fn evaluate(&self) -> Result<pidrive_eval::ModelSummary> {
        evaluate_model(&self.model, &self.norm, &self.val, self.cfg.seed, &self.inner)
    }
}

/// What a step's update did: the first epoch's KL, the clip fractions and gradient norms summed
/// over the epochs, the largest |log ratio|, the last epoch's loss, the learning rate.
#[derive(Default)]
pub(crate) struct UpdateStats {
    pub(crate) kl_first: f64,
    pub(crate) clip_sum: f64,
    pub(crate) ratio_dev: f64,
    pub(crate) loss_last: f64,
    pub(crate) grad_norm_sum: f64,
    pub(crate) lr: f64,
    /// The imitation anchor's flow loss in the last epoch (`None`: no anchor).
    pub(crate) anchor_last: Option<f64>,
}

impl UpdateStats {
    /// The update's lines of `metrics.jsonl` (clip fraction and gradient norm: epoch means).
    pub(crate) fn log(&self, m: &mut StepMetrics, epochs: usize) {
        m.push("grpo/kl", self.kl_first);
        m.push("grpo/clip_frac", self.clip_sum / epochs as f64);
        m.push("grpo/max_abs_log_ratio", self.ratio_dev);
        m.push("train/loss", self.loss_last);
        m.push("train/grad_norm", self.grad_norm_sum / epochs as f64);
        m.push("train/lr", self.lr);
        if let Some(anchor) = self.anchor_last {
            m.push("grpo/anchor_loss", anchor);
        }
    }
}

/// The evaluation line of step `step` and its selection score (lower is better): open loop the
/// validation clips' reward (or ADE, `select_by`), closed loop the validation routes' strict
/// driving score.
fn evaluate_for_log(trainer: &GrpoTrainer, step: usize) -> Result<(serde_json::Value, f64)> {
    if trainer.cfg.closed_loop() {
        return trainer.closed_loop_eval_line(step);
    }
    let e = trainer.evaluate()?;
    let score = if trainer.cfg.select_by == "ade" { e.ade_mean } else { -e.reward };
    Ok((eval_json(step, &e), score))
}

/// Runs (or resumes) GRPO into `run`; `stop_after` ends early after that many steps (tests).
pub fn train(
    cfg: &GrpoConfig,
    run: &Path,
    resume: bool,
    stop_after: Option<usize>,
    show_progress: bool,
) -> Result<GrpoSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    let mut trainer = GrpoTrainer::new(cfg)?;
    let mut optim = optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay);
    let mut state = PostState { step: 0, best_score: None, best_step: None };
    let metrics = run.join("metrics.jsonl");
    if resume && let Some(dir) = checkpoint::latest(run)? {
        (trainer.model, optim, state) = checkpoint::restore(&dir, cfg, trainer.model.clone(), optim)?;
        truncate_metrics(&metrics, state.step)?;
    } else {
        let _ = std::fs::remove_file(&metrics);
        // Step 0: the initial policy itself, for the curves and as the first candidate for
        // `best/` (a run whose updates never beat it on validation exports the init).
        let (line, score) = evaluate_for_log(&trainer, 0)?;
        append_jsonl(&metrics, &line)?;
        state.best_score = Some(score);
        state.best_step = Some(0);
        let dir = checkpoint::save(run, &trainer.model, &optim, 0, &state, &cfg.to_toml(), &trainer.norm)?;
        checkpoint::mark_best(run, &dir)?;
    }
    std::fs::write(run.join("config.toml"), cfg.to_toml())?;
    std::fs::write(run.join("norm_stats.json"), serde_json::to_string_pretty(&trainer.norm)?)?;

    let end = stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = if show_progress {
        crate::progress::bar(cfg.steps as u64, "grpo", "steps", "reward")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(state.step as u64);
    let mut last_reward = f64::NAN;
    let toml_text = cfg.to_toml();
    while state.step < end {
        let step = state.step;
        let m = trainer
            .step(step, &mut optim)
            .with_context(|| format!("GRPO stopped; the last good checkpoint is kept under {}", run.display()))?;
        state.step = step + 1;
        last_reward = m.get("reward/total").unwrap_or(f64::NAN);
        append_jsonl(&metrics, &m.json(state.step))?;
        bar.set_position(state.step as u64);
        bar.set_message(format!("{last_reward:.3}"));
        let mut improved = false;
        if state.step.is_multiple_of(cfg.eval_every) || state.step == cfg.steps {
            let (line, score) = evaluate_for_log(&trainer, state.step)?;
            append_jsonl(&metrics, &line)?;
            if state.best_score.is_none_or(|b| score < b) {
                state.best_score = Some(score);
                state.best_step = Some(state.step);
                improved = true;
            }
        }
        if state.step.is_multiple_of(cfg.save_every) || state.step == end || improved {
            let dir = checkpoint::save(run, &trainer.model, &optim, state.step, &state, &toml_text, &trainer.norm)?;
            if improved {
                checkpoint::mark_best(run, &dir)?;
            }
        }
    }
    bar.finish();
    Ok(GrpoSummary {
        steps: state.step,
        final_reward: last_reward,
        best_step: state.best_step,
        best_score: state.best_score,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
