//! DAgger with the world's expert (Ross, Gordon & Bagnell 2011; DESIGN.md §5.4): behavior
//! cloning's compounding error cured by labelling the states the policy itself visits.
//!
//! One round k = 1 … `rounds`:
//! 1. Drive `routes_per_round` closed-loop routes drawn from the *training* route seeds (never
//!    validation or test; `RouteSplit::Train`, a seed per round) with the mixture π_k: at every
//!    replanning the expert drives the next 0.1 s with probability β_k = `beta` ·
//!    `beta_decay`^(k−1), the current policy otherwise (`Driver::Mixed`).
//! 2. Every `label_every`-th replanning state of every route is labelled by the expert: its own
//!    6.4 s drive from that exact world state, simulated on a copy of the world
//!    (`pidrive_sim::episode::label_state`), with the policy's executed poses as the history and
//!    the camera frame the policy saw. States the expert cannot drive on cleanly from are
//!    dropped and counted; with `label_collisions`, those from which it collides are labelled
//!    with its drive to the collision and its hardest braking on to a stand.
//! 3. The round's states are written as a data set (`ROUND_DIR/round-KK`, the shard format) and
//!    aggregated with the earlier rounds' and the BC train split.
//! 4. `steps_per_round` flow-matching steps on the aggregate: each batch row from the DAgger
//!    states with probability `dagger_fraction`, from the BC data otherwise.
//! 5. The policy (the weight average of the fine-tuned weights, `ema_decay`) drives the
//!    `val_routes` validation routes; the strict driving score (with its
//!    95% interval) is logged and picks `best/` (round 0 is the initial policy, saved as the
//!    run's first checkpoint, so `best/` may be it).
//!
//! A checkpoint ends every round; `--resume` continues after the last finished round (the
//! rounds' data sets are reread, a half-written one is redrawn — every draw is a function of
//! the seed and the round's starting model, so the redraw is the same).

use crate::bc::{Replicas, step_grads};
use crate::checkpoint::{self, PostState};
use crate::config::{TrainConfig, layered};
use crate::data::{BatchOptions, LoadedSample, assemble, load_split, step_rng};
use crate::ema::Ema;
use crate::optim::{clip_grad_norm, optimizer_with};
use crate::runlog::{append_jsonl, truncate_metrics};
use anyhow::{Context, Result};
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use indicatif::ProgressBar;
use pidrive_core::sample::Sample;
use pidrive_eval::closed_loop::{ClosedLoopSummary, DriveConfig, Driver, RouteSplit, Visit, benchmark_routes};
use pidrive_model::Pi05;
use pidrive_model::policy::{ModelNorm, Policy, load_policy};
use pidrive_model::prompt::BuiltinVocab;
use pidrive_sim::episode::{Label, OnCollision};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The synthesis settings of an expert label for a policy of `cfg`: frames at its image size,
/// and the earlier frame too for a two-frame policy.
pub fn label_config(cfg: &pidrive_model::Pi05Config) -> pidrive_sim::SynthConfig {
    let size = cfg.vision.image_size as u32;
    let camera = pidrive_sim::Camera::new(size, size, 70.0);
    pidrive_sim::SynthConfig { camera, prev_frame: cfg.num_images == 2, ..Default::default() }
}

/// The expert's label of a visited state (`pidrive_sim::episode::label_state` on a copy of its
/// world), a sample `id` of the train split; `None` where the expert cannot drive on
/// (`on_collision` says whether a collision within the horizon is such a state).
pub fn label_visit(
    v: &Visit,
    id: &str,
    synth: &pidrive_sim::SynthConfig,
    on_collision: OnCollision,
) -> Result<Option<Label>> {
    let (r, prev) = (v.route, v.prev_view);
    pidrive_sim::episode::label_state(
        r.seed,
        &r.scenario,
        v.world,
        v.expert,
        v.poses,
        prev,
        id,
        "train",
        synth,
        on_collision,
    )
    .with_context(|| format!("labelling {id}"))
}

/// Streams of `data::step_rng`.
const BATCH_STREAM: u64 = 20;
const AUGMENT_STREAM: u64 = 21;

/// Where a run keeps its rounds' data sets.
pub const ROUND_DIR: &str = "rounds";

/// Every hyper-parameter of a DAgger run (`config.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaggerConfig {
    /// The BC data set: its train split is aggregated with the rounds' states.
    pub data: PathBuf,
    /// The policy to start from (a BC run or checkpoint).
    pub init: PathBuf,
    pub seed: u64,
    pub rounds: usize,
    /// Training routes driven per round (kinds cycling as the benchmark's, night on odd ones).
    pub routes_per_round: usize,
    /// Round 1's probability that the expert drives an interval, and its decay per round.
    pub beta: f64,
    pub beta_decay: f64,
    /// Every how many replanning states (10 Hz) one is labelled.
    pub label_every: usize,
    pub steps_per_round: usize,
    pub batch_size: usize,
    /// Share of each batch drawn from the aggregated DAgger states (the rest from BC's data).
    pub dagger_fraction: f64,
    pub lr: f64,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip_norm: f64,
    pub command_dropout: f64,
    /// Fraction of fine-tuning samples whose prompt holds the speed alone (BC's key).
    #[serde(default)]
    pub state_dropout: f64,
    /// The flow loss as BC's (`TrainConfig`'s keys of the same names).
    pub flow_draws: usize,
    pub curvature_loss_weight: f64,
    pub time_beta_alpha: f64,
    pub time_beta_beta: f64,
    /// BC's `keyframe_weight`: the fine-tuning's flow loss weighs each sample by how far its
    /// label departs from continuing the state's motion; 0 weighs every sample 1.
    #[serde(default)]
    pub keyframe_weight: f64,
    /// Label the states from which the expert collides within the horizon too: its label runs
    /// to the collision and on with its hardest braking to a stand (`OnCollision::BrakeThrough`;
    /// DESIGN.md §5.4). False drops them, as the clean expert's data has none.
    #[serde(default)]
    pub label_collisions: bool,
    /// Keep the SigLIP tower as the init has it (BC's demo recipe freezes it).
    pub freeze_vision: bool,
    /// The weight average that drives, is validated and exported (`ema::Ema`; 0: the trained
    /// weights themselves). BC's policy is its average; fine-tuning its raw weights would
    /// start from a noisier policy than the one that drove.
    pub ema_decay: f64,
    /// The closed-loop drives: the expert's drive after take-over that sets a route's goal,
    /// the budget factor, the sampling temperature the policy drives at (0: deterministic, as
    /// the benchmark drives).
    pub drive_duration_s: f64,
    pub time_factor: f64,
    pub noise_scale: f32,
    /// Validation routes per evaluation (the benchmark's validation seeds, `val_route_seed`).
    pub val_routes: usize,
    pub val_route_seed: u64,
    /// BC's key of the same name; 2 by default, as BC's `tiny` preset.
    pub data_parallel: usize,
    #[serde(default = "crate::config::cpu")]
    pub device: String,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        Self {
            data: PathBuf::from("runs/data"),
            init: PathBuf::from("runs/demo/bc"),
            seed: 0,
            rounds: 3,
            routes_per_round: 36,
            beta: 0.5,
            beta_decay: 0.5,
            label_every: 2,
            steps_per_round: 300,
            batch_size: 8,
            dagger_fraction: 0.5,
            lr: 1e-4,
            warmup_steps: 20,
            final_lr_fraction: 0.1,
            weight_decay: 0.0,
            beta1: 0.9,
            beta2: 0.95,
            grad_clip_norm: 1.0,
            command_dropout: 0.0,
            state_dropout: 0.0,
            flow_draws: 1,
            curvature_loss_weight: 4.0,
            time_beta_alpha: 1.5,
            time_beta_beta: 1.0,
            keyframe_weight: 0.0,
            label_collisions: false,
            freeze_vision: true,
            ema_decay: 0.99,
            drive_duration_s: 10.0,
            time_factor: 1.5,
            noise_scale: 0.0,
            val_routes: 27,
            val_route_seed: 0,
            data_parallel: 2,
            device: crate::config::cpu(),
        }
    }
}

impl DaggerConfig {
    /// Defaults, then an optional TOML file, then `key=value` overrides.
    pub fn resolve(file: Option<&Path>, sets: &[String]) -> Result<Self, String> {
        let cfg: Self = layered(&Self::default(), file, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        use pidrive_core::range::{Range, check_all, check_count};
        crate::config::single_device(&self.device)?;
        for (key, v) in [
            ("rounds", self.rounds),
            ("routes_per_round", self.routes_per_round),
            ("steps_per_round", self.steps_per_round),
            ("batch_size", self.batch_size),
            ("label_every", self.label_every),
            ("val_routes", self.val_routes),
            ("flow_draws", self.flow_draws),
        ] {
            check_count(key, v, 1, 1 << 24)?;
        }
        check_count("data_parallel", self.data_parallel, 1, self.batch_size)?;
        crate::config::optimiser_ranges(
            self.lr,
            self.beta1,
            self.beta2,
            self.weight_decay,
            self.grad_clip_norm,
            self.final_lr_fraction,
        )?;
        check_all(&[
            ("beta", self.beta, Range::UNIT),
            ("beta_decay", self.beta_decay, Range::UNIT),
            ("dagger_fraction", self.dagger_fraction, Range::UNIT),
            ("command_dropout", self.command_dropout, Range::UNIT),
            ("state_dropout", self.state_dropout, Range::UNIT),
            ("ema_decay", self.ema_decay, Range::UNIT_HALF_OPEN),
            ("curvature_loss_weight", self.curvature_loss_weight, Range::POSITIVE),
            ("time_beta_alpha", self.time_beta_alpha, Range::POSITIVE),
            ("time_beta_beta", self.time_beta_beta, Range::POSITIVE),
            ("keyframe_weight", self.keyframe_weight, Range::closed(0.0, 100.0)),
            ("drive_duration_s", self.drive_duration_s, Range { lo: 0.0, lo_open: true, hi: 600.0, hi_open: false }),
            ("time_factor", self.time_factor, Range::closed(1.0, 10.0)),
            ("noise_scale", self.noise_scale as f64, Range::closed(0.0, 10.0)),
        ])
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// β of round `k` (1-based).
    pub fn beta_at(&self, round: usize) -> f64 {
        self.beta * self.beta_decay.powi(round as i32 - 1)
    }

    pub fn total_steps(&self) -> usize {
        self.rounds * self.steps_per_round
    }

    /// Warm-up, then cosine decay over all rounds' steps.
    pub fn lr_at(&self, step: usize) -> f64 {
        crate::config::warmup_cosine(self.lr, self.warmup_steps, self.total_steps(), self.final_lr_fraction, step)
    }

    /// The flow loss's settings as BC's step reads them.
    fn loss_config(&self) -> TrainConfig {
        TrainConfig {
            seed: self.seed,
            batch_size: self.batch_size,
            flow_draws: self.flow_draws,
            curvature_loss_weight: self.curvature_loss_weight,
            time_beta_alpha: self.time_beta_alpha,
            time_beta_beta: self.time_beta_beta,
            meta_loss_weight: 0.0,
            scene_loss_weight: 0.0,
            data_parallel: self.data_parallel,
            device: self.device.clone(),
            ..TrainConfig::preset("debug").expect("the debug preset exists")
        }
    }

    /// Round `round`'s drive: `routes_per_round` training routes, their seed a function of the
    /// run's seed and the round.
    pub fn round_drive(&self, round: usize) -> DriveConfig {
        self.drive_config(self.routes_per_round, RouteSplit::Train, self.seed ^ ((round as u64) << 32))
    }

    /// The closed-loop drive of `routes` routes of `split` from `seed`.
    fn drive_config(&self, routes: usize, split: RouteSplit, seed: u64) -> DriveConfig {
        DriveConfig {
            routes,
            seed,
            split,
            duration_s: self.drive_duration_s,
            time_factor: self.time_factor,
            ..Default::default()
        }
    }
}

/// A DAgger run's resume state: the rounds finished, the fine-tuning steps taken, the best
/// validation score (negated, as every trainer keeps "lower is better") and its round.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DaggerState {
    pub round: usize,
    #[serde(flatten)]
    pub post: PostState,
    pub best_round: Option<usize>,
}

#[derive(Clone, Debug, Serialize)]
pub struct DaggerSummary {
    pub rounds: usize,
    pub steps: usize,
    pub states: usize,
    pub best_round: Option<usize>,
    pub best_val_driving_score: Option<f64>,
    pub wall_s: f64,
}

/// What a round's drive collected.
#[derive(Default)]
struct Collected {
    samples: Vec<Sample>,
    visited: usize,
    unlabelled: usize,
    /// Of `samples`, the labels that ran through a collision (`label_collisions`).
    through_collision: usize,
}

/// The run's models and data.
struct Dagger {
    cfg: DaggerConfig,
    model: Pi05,
    norm: ModelNorm,
    inner: Device,
    replicas: Replicas,
    ema: Option<Ema>,
    bc_data: Vec<LoadedSample>,
    dagger_data: Vec<LoadedSample>,
    val_routes: Vec<pidrive_eval::closed_loop::Route>,
}

impl Dagger {
    fn new(cfg: &DaggerConfig) -> Result<Self> {
        let inner = crate::config::single_device(&cfg.device).map_err(anyhow::Error::msg)?;
        let device = inner.clone().autodiff();
        let init = load_policy(&cfg.init, &device).with_context(|| format!("DAgger init {}", cfg.init.display()))?;
        let mut model = init.model;
        anyhow::ensure!(
            model.cfg.vocab_size >= BuiltinVocab::SIZE,
            "the init model's vocabulary ({}) is smaller than the built-in one",
            model.cfg.vocab_size
        );
        if cfg.freeze_vision {
            model.vision = model.vision.no_grad();
        }
        let bc_data = load_split(&cfg.data, "train", model.cfg.vision.image_size, None)?;
        let val_routes = benchmark_routes(&cfg.drive_config(cfg.val_routes, RouteSplit::Val, cfg.val_route_seed));
        let replicas = Replicas::new(&cfg.loss_config())?;
        let ema = (cfg.ema_decay > 0.0).then(|| Ema::new(&model, cfg.ema_decay));
        Ok(Self {
            cfg: cfg.clone(),
            ema,
            model,
            norm: init.norm,
            inner,
            replicas,
            bc_data,
            dagger_data: Vec::new(),
            val_routes,
        })
    }

    /// The weights that drive: the average, or the trained weights without one.
    fn policy_model(&self) -> Pi05 {
        self.ema.as_ref().map_or_else(|| self.model.valid(), |e| e.model.clone())
    }

    /// The current policy as the drives run it (inference device, the configured temperature).
    fn policy(&self) -> Policy {
        Policy {
            model: self.policy_model(),
            norm: self.norm.clone(),
            dir: PathBuf::new(),
            noise_scale: self.cfg.noise_scale,
        }
    }

    /// Round `round`'s drive of training routes with the mixture, and the expert's labels of
    /// the visited states.
    fn collect(&self, round: usize) -> Result<(Collected, ClosedLoopSummary)> {
        let cfg = &self.cfg;
        let drive = cfg.round_drive(round);
        let routes = benchmark_routes(&drive);
        let policy = self.policy();
        let synth = label_config(&policy.model.cfg);
        let mut got = Collected::default();
        let on_collision = if cfg.label_collisions { OnCollision::BrakeThrough } else { OnCollision::Drop };
        let mut observe = |v: Visit| -> Result<()> {
            if !v.tick.is_multiple_of(cfg.label_every) {
                return Ok(());
            }
            got.visited += 1;
            let id = format!("dagger-r{round:02}-route{:03}-t{:03}", v.route.index, v.tick);
            match label_visit(&v, &id, &synth, on_collision)? {
                Some(l) => {
                    got.through_collision += l.collided as usize;
                    got.samples.push(l.sample);
                }
                None => got.unlabelled += 1,
            }
            Ok(())
        };
        let driver = Driver::Mixed { policy: &policy, beta: cfg.beta_at(round), seed: cfg.seed ^ round as u64 };
        let (_, summary) =
            pidrive_eval::closed_loop::drive_observed(&driver, &routes, &drive, &self.inner, &mut observe)?;
        Ok((got, summary))
    }

    /// The current policy on the validation routes.
    fn validate(&self) -> Result<ClosedLoopSummary> {
        let drive = self.cfg.drive_config(self.cfg.val_routes, RouteSplit::Val, self.cfg.val_route_seed);
        let policy = self.policy();
        Ok(pidrive_eval::closed_loop::drive(&Driver::Policy(&policy), &self.val_routes, &drive, &self.inner)?.1)
    }

    /// One fine-tuning step on the aggregate; the flow loss.
    fn step(&mut self, step: usize, optim: &mut ModuleOptimizer, run: &Path, metrics: &Path) -> Result<f64> {
        let cfg = self.cfg.clone();
        let t = Instant::now();
        let mut rng = step_rng(cfg.seed, BATCH_STREAM, step as u64);
        let (nb, nd) = (self.bc_data.len(), self.dagger_data.len());
        let picks: Vec<(bool, usize)> = (0..cfg.batch_size)
            .map(|_| {
                let from_dagger = nd > 0 && (nb == 0 || rng.random_bool(cfg.dagger_fraction));
                (from_dagger, rng.random_range(0..if from_dagger { nd } else { nb }))
            })
            .collect();
        let rows: Vec<LoadedSample> =
            picks.iter().map(|&(d, i)| if d { self.dagger_data[i].clone() } else { self.bc_data[i].clone() }).collect();
        let idx: Vec<usize> = (0..rows.len()).collect();
        let opts = BatchOptions {
            command_dropout: cfg.command_dropout,
            state_dropout: cfg.state_dropout,
            keyframe_weight: cfg.keyframe_weight,
            ..BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta))
        };
        let tokenizer = BuiltinVocab::new();
        let mut arng = step_rng(cfg.seed, AUGMENT_STREAM, step as u64);
        let batch = assemble(&rows, &idx, &self.model.cfg, &self.norm, &tokenizer, &opts, &mut arng)?;
        let out = step_grads(&self.model, None, &batch, None, &cfg.loss_config(), step, &self.replicas)?;
        crate::optim::ensure_finite(step, "training loss", out.flow, run)?;
        let mut grads = out.model;
        let grad_norm = clip_grad_norm(&self.model, &mut grads, cfg.grad_clip_norm);
        crate::optim::ensure_finite(step, "gradient norm", grad_norm, run)?;
        let lr = cfg.lr_at(step);
        self.model = optim.step(lr, self.model.clone(), grads);
        if let Some(e) = self.ema.as_mut() {
            e.update(&self.model, step);
        }
        let sps = cfg.batch_size as f64 / t.elapsed().as_secs_f64();
        let dagger_rows = picks.iter().filter(|p| p.0).count() as f64 / cfg.batch_size as f64;
        append_jsonl(
            metrics,
            &serde_json::json!({"step": step + 1, "train/loss": out.flow, "train/lr": lr, "train/grad_norm": grad_norm, "train/samples_per_s": sps, "dagger/batch_fraction": dagger_rows}),
        )?;
        Ok(out.flow)
    }
}

/// The validation line of `metrics.jsonl` after round `round` (at fine-tuning step `step`).
fn eval_json(step: usize, round: usize, s: &ClosedLoopSummary) -> serde_json::Value {
    serde_json::json!({
        "step": step,
        "dagger/round": round,
        "eval/driving_score": s.driving_score,
        "eval/driving_score_ci95_lo": s.driving_score_ci95[0],
        "eval/driving_score_ci95_hi": s.driving_score_ci95[1],
        "eval/driving_score_b2d": s.driving_score_b2d,
        "eval/route_completion": s.route_completion,
        "eval/collision_vehicle": s.collision_vehicle,
        "eval/off_road": s.off_road,
        "eval/route_deviation": s.route_deviation,
        "eval/timeout": s.timeout,
        "eval/wrong_lane_time": s.wrong_lane_time,
    })
}

/// Writes a round's labelled states as a data set (through a temporary directory renamed into
/// place, so a killed run leaves a whole round or none).
fn write_round(run: &Path, round: usize, samples: &[Sample], beta: f64) -> Result<PathBuf> {
    let dir = round_dir(run, round);
    let tmp = run.join(ROUND_DIR).join(format!(".tmp-round-{round:02}"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    let mut writer = pidrive_data::SplitWriter::new(&tmp, "train")?;
    for s in samples {
        writer.push(s.clone())?;
    }
    let mut splits = std::collections::BTreeMap::new();
    splits.insert("train".to_string(), writer.finish()?);
    let generator = serde_json::json!({"kind": "pidrive-dagger", "round": round, "beta": beta, "world_version": pidrive_sim::WORLD_VERSION});
    pidrive_data::Manifest {
        schema_version: pidrive_data::SCHEMA_VERSION,
        source: "synthetic".into(),
        generator,
        splits,
    }
    .save(&tmp)?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::rename(&tmp, &dir)?;
    Ok(dir)
}

/// A round's labelled states (none when every visited state was unlabellable).
fn load_round(dir: &Path, image_size: usize) -> Result<Vec<LoadedSample>> {
    let rows = pidrive_data::Manifest::load(dir)?.splits.get("train").map_or(0, |e| e.rows);
    if rows == 0 { Ok(Vec::new()) } else { load_split(dir, "train", image_size, None) }
}

/// Drops the metrics lines of rounds after `round` (written by a round that did not finish).
fn retain_rounds(metrics: &Path, round: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(metrics) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["dagger/round"].as_u64())
                .is_none_or(|r| r as usize <= round)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    let tmp = metrics.with_extension("jsonl.tmp");
    std::fs::write(&tmp, kept)?;
    std::fs::rename(&tmp, metrics)?;
    Ok(())
}

/// Where round `round`'s data set lives.
pub fn round_dir(run: &Path, round: usize) -> PathBuf {
    run.join(ROUND_DIR).join(format!("round-{round:02}"))
}

/// Runs (or resumes) DAgger into `run`; `stop_after_rounds` ends early after that many
/// finished rounds (tests).
pub fn train(
    cfg: &DaggerConfig,
    run: &Path,
    resume: bool,
    stop_after_rounds: Option<usize>,
    show_progress: bool,
) -> Result<DaggerSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    let mut d = Dagger::new(cfg)?;
    let mut optim = optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay);
    let mut state = DaggerState::default();
    let metrics = run.join("metrics.jsonl");
    let toml_text = cfg.to_toml();
    std::fs::write(run.join("config.toml"), &toml_text)?;
    std::fs::write(run.join("norm_stats.json"), serde_json::to_string_pretty(&d.norm)?)?;
    match if resume { checkpoint::latest(run)? } else { None } {
        Some(dir) => {
            (d.model, optim, state) = checkpoint::restore(&dir, cfg, d.model.clone(), optim)?;
            if let Some(e) = d.ema.as_mut() {
                e.model =
                    e.model.clone().try_load_file(dir.join("ema.bpk")).map_err(|err| {
                        anyhow::anyhow!("loading the weight average {}/ema.bpk: {err:?}", dir.display())
                    })?;
            }
            truncate_metrics(&metrics, state.post.step)?;
            for r in 1..=state.round {
                let data = load_round(&round_dir(run, r), d.model.cfg.vision.image_size)
                    .with_context(|| format!("round {r}'s data set (resuming)"))?;
                d.dagger_data.extend(data);
            }
            // A round killed after its collection line: that line goes with the redrawn round.
            retain_rounds(&metrics, state.round)?;
            // `latest` may have been written without `best/` following it.
            if let Some(step) = state.post.best_step {
                checkpoint::mark_best(run, &run.join("checkpoints").join(checkpoint::checkpoint_name(step)))?;
            }
        }
        None => start_fresh(&mut d, &optim, &mut state, run, &metrics, &toml_text)?,
    }
    let bar = if show_progress {
        crate::progress::bar(cfg.total_steps() as u64, "dagger", "steps", "val DS")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(state.post.step as u64);
    let last_round = stop_after_rounds.map_or(cfg.rounds, |r| r.min(cfg.rounds));
    while state.round < last_round {
        let round = state.round + 1;
        let t = Instant::now();
        run_round(&mut d, &mut optim, &mut state, round, run, &metrics, &bar).with_context(|| {
            format!("DAgger round {round} stopped; the last good checkpoint is kept under {}", run.display())
        })?;
        let val = d.validate()?;
        let mut line = eval_json(state.post.step, round, &val);
        line["dagger/round_s"] = serde_json::json!(t.elapsed().as_secs_f64());
        append_jsonl(&metrics, &line)?;
        bar.set_message(format!("{:.3}", val.driving_score));
        state.round = round;
        let improved = state.post.best_score.is_none_or(|b| -val.driving_score < b);
        if improved {
            state.post.best_score = Some(-val.driving_score);
            state.post.best_step = Some(state.post.step);
            state.best_round = Some(round);
        }
        let dir = save(&d, &optim, &state, run, &toml_text)?;
        if improved {
            checkpoint::mark_best(run, &dir)?;
        }
    }
    bar.finish();
    Ok(DaggerSummary {
        rounds: state.round,
        steps: state.post.step,
        states: d.dagger_data.len(),
        best_round: state.best_round,
        best_val_driving_score: state.post.best_score.map(|s| -s),
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Round 0: the initial policy on the validation routes, saved as the run's first checkpoint
/// (and `best/` until a round beats it).
fn start_fresh(
    d: &mut Dagger,
    optim: &ModuleOptimizer,
    state: &mut DaggerState,
    run: &Path,
    metrics: &Path,
    toml_text: &str,
) -> Result<()> {
    let _ = std::fs::remove_file(metrics);
    let _ = std::fs::remove_dir_all(run.join(ROUND_DIR));
    let val = d.validate()?;
    append_jsonl(metrics, &eval_json(0, 0, &val))?;
    *state = DaggerState {
        round: 0,
        post: PostState { step: 0, best_score: Some(-val.driving_score), best_step: Some(0) },
        best_round: Some(0),
    };
    let dir = save(d, optim, state, run, toml_text)?;
    checkpoint::mark_best(run, &dir)
}

/// A checkpoint of the run: the trained weights (`model.bpk`, what a resume continues), the
/// policy (`model.safetensors`: the average when there is one, also kept as `ema.bpk`).
fn save(d: &Dagger, optim: &ModuleOptimizer, state: &DaggerState, run: &Path, toml_text: &str) -> Result<PathBuf> {
    let ema = &d.ema;
    let extra = |dir: &Path| match ema {
        Some(e) => e
            .model
            .clone()
            .save_file(dir.join("ema.bpk"))
            .map_err(|err| anyhow::anyhow!("saving the weight average: {err:?}")),
        None => Ok(()),
    };
    let policy = d.policy_model();
    checkpoint::save_policy(run, &d.model, &policy, optim, state.post.step, state, toml_text, &d.norm, extra)
}

/// One round: the mixture's drive and the expert's labels, the round's data set, the
/// fine-tuning steps on the aggregate.
fn run_round(
    d: &mut Dagger,
    optim: &mut ModuleOptimizer,
    state: &mut DaggerState,
    round: usize,
    run: &Path,
    metrics: &Path,
    bar: &ProgressBar,
) -> Result<()> {
    let t = Instant::now();
    let (got, train_summary) = d.collect(round)?;
    let beta = d.cfg.beta_at(round);
    let dir = write_round(run, round, &got.samples, beta)?;
    d.dagger_data.extend(load_round(&dir, d.model.cfg.vision.image_size)?);
    append_jsonl(
        metrics,
        &serde_json::json!({
            "step": state.post.step,
            "dagger/round": round,
            "dagger/beta": beta,
            "dagger/visited": got.visited,
            "dagger/labelled": got.samples.len(),
            "dagger/unlabelled": got.unlabelled,
            "dagger/labelled_through_collision": got.through_collision,
            "dagger/aggregate": d.dagger_data.len(),
            "dagger/train_driving_score": train_summary.driving_score,
            "dagger/collect_s": t.elapsed().as_secs_f64(),
        }),
    )?;
    for _ in 0..d.cfg.steps_per_round {
        d.step(state.post.step, optim, run, metrics)?;
        state.post.step += 1;
        bar.set_position(state.post.step as u64);
    }
    Ok(())
}
