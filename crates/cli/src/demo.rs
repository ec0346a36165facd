//! `pidrive demo`: the main job on the embedded synthetic data — synthesise (or reuse) the data,
//! pre-train the vision tower on scene labels (the stand-in for pi05_base's SigLIP), train BC
//! from it, post-train Flow-GRPO and the Flow-DPO ablation (naive and anchored, safety judge)
//! from BC (each stage reused when already finished), evaluate on the 200 test clips beside the
//! baselines — sampling at noise scale 1 (`models`) and deterministically at 0
//! (`deterministic.models`) — drive every model closed-loop on the benchmark routes at noise
//! scale 0, and write `OUT/REPORT.md`, `OUT/report.json` (with a `closed_loop` section keyed like
//! `models`) and the figures.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

pub struct DemoPlan {
    pub train: usize,
    pub val: usize,
    pub test: usize,
    pub image: u32,
    pub vision_steps: usize,
    pub vision_batch: usize,
    pub bc_steps: usize,
    pub bc_batch: usize,
    /// BC's warm-up, evaluation and checkpoint intervals (steps).
    pub bc_warmup: usize,
    pub bc_eval_every: usize,
    pub bc_save_every: usize,
    /// BC's data-parallel replicas (`data_parallel`): two threads train the same batch-8 step
    /// ≈ 1.6× faster on two cores, so the 15-minute budget holds more steps.
    pub bc_data_parallel: usize,
    /// BC's weight average (`ema_decay`; the average is evaluated, picked and exported): it makes
    /// the recipe less dependent on the training seed (docs/results/bc-seeds-2026-12-13.md).
    pub bc_ema_decay: f64,
    /// BC's `curvature_loss_weight`: the flow loss weights the curvature channel 4× the
    /// acceleration's, so that bends, whose curvature is a small fraction of the junction-set σ,
    /// are read from the camera (docs/results/bc-brake-lights-2026-12-13.md, on test). On the
    /// whole-episode data's validation split the plain mean (1) plans 0.40 m closer, as well on
    /// bends (docs/results/bc-curvature-weight-val-2026-12-24.md): the committed demo used 4.
    pub bc_curvature_loss_weight: f64,
    pub grpo_steps: usize,
    pub dpo_steps: usize,
    pub drive_routes: usize,
    /// The training and selection drives' goal (DAgger, closed-loop GRPO): the expert's
    /// progress in this many seconds after take-over.
    pub drive_duration_s: f64,
    /// The closed-loop benchmark's goal (`pidrive drive --duration`, its default 12 s). On 108
    /// validation routes constant velocity scores 0.425 with 10 s, 0.376 with 12 s and 0.348 with
    /// 14 s, the expert 1.000, 1.000 and 0.981: a goal further past each route's manoeuvre stops
    /// crediting the straight driver's progress before it, while the expert still reaches it.
    pub bench_duration_s: f64,
    /// Clips per scenario episode and the recovery fraction of the data (`pidrive synth`).
    pub clips_per_episode: usize,
    pub recovery_fraction: f64,
    /// DAgger after BC: rounds, training routes per round, fine-tuning steps per round,
    /// validation routes per evaluation.
    pub dagger_rounds: usize,
    pub dagger_routes: usize,
    pub dagger_steps: usize,
    pub dagger_val_routes: usize,
    /// DAgger's peak learning rate and warm-up steps.
    pub dagger_lr: f64,
    pub dagger_warmup: usize,
    /// The DPO rows drive the first this many test routes, and the best policy's blind variant
    /// the first `blind_drive_routes` (subsets, to keep the demo within its time).
    pub dpo_drive_routes: usize,
    pub blind_drive_routes: usize,
    /// The GRPO row (open-loop post-training) drives the first this many test routes.
    pub grpo_drive_routes: usize,
    /// Closed-loop GRPO: steps, training routes per step, rollouts per route, validation routes
    /// (driven before the first and after the last step), and the test routes its row drives.
    pub grpo_cl_steps: usize,
    pub grpo_cl_routes_per_step: usize,
    pub grpo_cl_group: usize,
    pub grpo_cl_val_routes: usize,
    pub grpo_cl_drive_routes: usize,
}

impl DemoPlan {
    pub fn new(quick: bool) -> Self {
        if quick {
            Self {
                train: 400,
                val: 32,
                test: 200,
                image: 64,
                vision_steps: 8,
                vision_batch: 8,
                bc_steps: 60,
                bc_batch: 8,
                bc_warmup: 5,
                bc_eval_every: 20,
                bc_save_every: 20,
                bc_data_parallel: 2,
                bc_ema_decay: 0.0,
                bc_curvature_loss_weight: 4.0,
                grpo_steps: 4,
                dpo_steps: 4,
                drive_routes: 3,
                drive_duration_s: 4.0,
                bench_duration_s: 4.0,
                clips_per_episode: 8,
                recovery_fraction: 0.25,
                dagger_rounds: 1,
                dagger_routes: 2,
                dagger_steps: 4,
                dagger_val_routes: 2,
                dagger_lr: 1e-4,
                dagger_warmup: 1,
                dpo_drive_routes: 3,
                blind_drive_routes: 3,
                grpo_drive_routes: 3,
                grpo_cl_steps: 2,
                grpo_cl_routes_per_step: 1,
                grpo_cl_group: 2,
                grpo_cl_val_routes: 2,
                grpo_cl_drive_routes: 3,
            }
        } else {
            Self {
                // 1000 episodes of 8 clips.
                train: 8000,
                val: 200,
                test: 200,
                image: 64,
                vision_steps: 1000,
                vision_batch: 32,
                // Three times the earlier 5,000: over three seeds on the 108 validation routes it
                // drives +0.187 [+0.127, +0.255] better
                // (docs/results/bc-steps-and-temperature-val-2026-12-25.md); the stage took 13.8
                // minutes of the demo's 31.0 on the AMD EPYC with AVX-512.
                bc_steps: 15000,
                bc_batch: 8,
                bc_warmup: 200,
                bc_eval_every: 250,
                bc_save_every: 500,
                bc_data_parallel: 2,
                bc_ema_decay: 0.999,
                bc_curvature_loss_weight: 4.0,
                grpo_steps: GRPO_STEPS,
                dpo_steps: DPO_STEPS,
                // Twelve routes of each kind: narrow enough intervals to tell drivers apart.
                drive_routes: 108,
                drive_duration_s: 10.0,
                bench_duration_s: 12.0,
                clips_per_episode: 8,
                recovery_fraction: 0.25,
                // The stronger of the two recipes compared over three seeds on the validation
                // routes (docs/results/dagger-recipe-2026-12-18.md; the two were not told apart),
                // about 13 minutes estimated (16.9 measured before DAgger's steps stopped slowing).
                dagger_rounds: 3,
                dagger_routes: 54,
                dagger_steps: 1000,
                dagger_val_routes: 18,
                dagger_lr: 3e-4,
                dagger_warmup: 50,
                // Two and four routes of each kind: the full set takes 4.2 min per policy.
                dpo_drive_routes: 18,
                blind_drive_routes: 36,
                grpo_drive_routes: 36,
                // 8 steps of 2 routes × 4 rollouts at 10 Hz: about 4 minutes.
                grpo_cl_steps: 8,
                grpo_cl_routes_per_step: 2,
                grpo_cl_group: 4,
                grpo_cl_val_routes: 18,
                grpo_cl_drive_routes: 36,
            }
        }
    }

    /// How the data set's episodes are cut.
    pub fn episode(&self) -> pidrive_sim::EpisodeConfig {
        pidrive_sim::EpisodeConfig {
            clips_per_episode: self.clips_per_episode,
            recovery_fraction: self.recovery_fraction,
            ..Default::default()
        }
    }
}

fn data_matches(dir: &Path, plan: &DemoPlan, seed: u64) -> bool {
    let Ok(m) = pidrive_data::Manifest::load(dir) else { return false };
    let counts = &m.generator["counts"];
    m.generator["seed"] == seed
        && m.generator["world_version"] == pidrive_sim::WORLD_VERSION
        && counts["train"] == plan.train
        && counts["val"] == plan.val
        && counts["test"] == plan.test
        && m.generator["config"]["camera"]["width"] == plan.image
        && serde_json::to_value(plan.episode()).is_ok_and(|e| m.generator["config"]["episode"] == e)
}

/// The full demo's GRPO length.
const GRPO_STEPS: usize = 60;
/// The full demo's DPO length per variant.
const DPO_STEPS: usize = 40;
/// λ of the anchored DPO variant.
const DPO_ANCHOR: f64 = 1.0;
/// The second evaluation's and closed-loop driving's sampling temperature: a driving stack
/// wants one deterministic plan per frame.
const DRIVE_NOISE_SCALE: f32 = 0.0;

/// Whether a stage's run has finished `steps` steps with exactly `config_toml`. A run trained
/// with another config (an older demo, a changed recipe) can be neither reused nor resumed: it
/// is removed, and the stage starts again.
fn finished(run: &Path, steps: usize, config_toml: &str) -> Result<bool> {
    let Some(dir) = pidrive_train::checkpoint::latest(run).ok().flatten() else { return Ok(false) };
    let saved = std::fs::read_to_string(dir.join("config.toml")).unwrap_or_default();
    if saved != config_toml {
        eprintln!("[demo] {} was trained with another config; starting it again", run.display());
        std::fs::remove_dir_all(run)?;
        return Ok(false);
    }
    Ok(std::fs::read_to_string(dir.join("state.json"))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .is_some_and(|v| v["step"].as_u64() == Some(steps as u64)))
}

/// The `--set`s both post-training stages share: from `init`, `steps` long, evaluated and
/// checkpointed `evals` times on `eval_scenes` validation scenes.
fn post_sets(init: &Path, data: &Path, steps: usize, evals: usize, eval_scenes: usize, seed: u64) -> Vec<String> {
    let every = (steps / evals).max(1);
    vec![
        format!("init={:?}", init.display().to_string()),
        format!("data={:?}", data.display().to_string()),
        format!("steps={steps}"),
        format!("seed={seed}"),
        format!("eval_every={every}"),
        format!("eval_scenes={eval_scenes}"),
        format!("save_every={every}"),
    ]
}

/// A training stage of the demo: its run folder, its length and config, and the log lines that
/// say whether it is reused or trained.
struct Stage<'a> {
    run: &'a Path,
    steps: usize,
    config_toml: String,
    /// What a reused run is called ("the finished BC run").
    reused: String,
    /// What training it is ("behavior cloning, tiny preset, 60 steps").
    training: String,
}

/// What running a stage did.
struct StageRun {
    /// Whether it trained (or resumed), rather than reusing a finished run.
    trained: bool,
    wall_s: f64,
}

impl Stage<'_> {
    /// Reuses the run when it finished with the same config; otherwise trains it with `train`
    /// (given whether to resume a stopped run).
    fn run_or_reuse(&self, train: impl FnOnce(bool) -> Result<()>) -> Result<StageRun> {
        let started = std::time::Instant::now();
        let trained = !finished(self.run, self.steps, &self.config_toml)?;
        if trained {
            let resume = self.run.join("latest").exists();
            eprintln!("[demo] {}{}", self.training, if resume { " (resuming)" } else { "" });
            train(resume)?;
        } else {
            eprintln!("[demo] reusing {} in {}", self.reused, self.run.display());
        }
        Ok(StageRun { trained, wall_s: started.elapsed().as_secs_f64() })
    }
}

/// The demo's runs, stage by stage.
struct Runs {
    data: PathBuf,
    vision: StageRun,
    bc: StageRun,
    bc_figures: Vec<PathBuf>,
    dagger: StageRun,
    dagger_figures: Vec<PathBuf>,
    /// What GRPO and DPO start from: `bc` or `dagger`, whichever drove the validation routes
    /// better (DAgger's round 0 is BC itself).
    post_init: &'static str,
    grpo: StageRun,
    grpo_figures: Vec<PathBuf>,
    grpo_closed_loop: StageRun,
    grpo_closed_loop_figures: Vec<PathBuf>,
    dpo_wall_s: f64,
    dpo_figures: Vec<(&'static str, Vec<PathBuf>)>,
}

pub fn run(out: &Path, quick: bool, seed: u64) -> Result<()> {
    let plan = DemoPlan::new(quick);
    std::fs::create_dir_all(out)?;
    let started = std::time::Instant::now();
    let runs = train_stages(out, &plan, seed)?;
    // The final report: the test split and the test routes (recipes are chosen on val).
    eprintln!("[demo] evaluating on the test split");
    let args = eval_args(out, &runs.data, seed);
    let report = crate::eval_cmd::run(&args)?;
    // The same policies integrating their ODE from the prior's mean: one deterministic chunk per
    // clip, without the spread a single draw pays for (DESIGN.md §6's protocol is the run above).
    eprintln!("[demo] evaluating on the test split at noise scale 0 (deterministic)");
    let det_args = crate::eval_cmd::EvalArgs {
        out: out.join("eval_deterministic"),
        noise_scale: DRIVE_NOISE_SCALE,
        ..args.clone()
    };
    let det_report = crate::eval_cmd::run(&det_args)?;
    eprintln!("[demo] closed-loop driving on {} routes (noise scale {DRIVE_NOISE_SCALE})", plan.drive_routes);
    let drive_started = std::time::Instant::now();
    let drive_report = crate::drive_cmd::run(&drive_args(out, &plan, &args.models, runs.post_init, seed))?;
    let drive_wall_s = drive_started.elapsed().as_secs_f64();
    let mut json = serde_json::to_value(&report)?;
    json["deterministic"] = serde_json::to_value(&det_report)?;
    json["closed_loop"] = serde_json::to_value(&drive_report.closed_loop)?;
    json["closed_loop_config"] = serde_json::to_value(&drive_report.config)?;
    json["closed_loop_noise_scale"] = serde_json::to_value(drive_report.noise_scale)?;
    json["closed_loop_paired_vs_bc"] = serde_json::to_value(&drive_report.paired_vs_bc)?;
    json["machine"] = serde_json::to_value(&drive_report.machine)?;
    std::fs::write(out.join("report.json"), serde_json::to_string_pretty(&json)?)?;
    let md = report_markdown(out, &plan, quick, seed, &runs, started.elapsed().as_secs_f64(), drive_wall_s)?;
    std::fs::write(out.join("REPORT.md"), &md)?;
    println!("{md}");
    Ok(())
}

/// Synthesis, vision pre-training, BC, GRPO and the two DPO variants, each reused when finished.
fn train_stages(out: &Path, plan: &DemoPlan, seed: u64) -> Result<Runs> {
    let data = synthesise_or_reuse(out, plan, seed)?;
    let data_arg = format!("data={:?}", data.display().to_string());
    let vision_dir = out.join("vision");
    let vision = vision_stage(&vision_dir, plan, &data_arg, seed)?;
    let bc_dir = out.join("bc");
    if vision.trained && bc_dir.exists() {
        // Trained from an older tower: stale, whatever its config says.
        std::fs::remove_dir_all(&bc_dir)?;
    }
    let bc = bc_stage(&bc_dir, &vision_dir, plan, &data_arg, seed)?;
    if bc.trained {
        // Post-training started from an older BC policy is stale now.
        remove_runs(out, &["dagger", "grpo", "grpo_closed_loop", "dpo", "dpo_anchored"])?;
    }
    let bc_figures = pidrive_viz::plot_losses(&bc_dir.join("metrics.jsonl"), out)?;
    let dagger_dir = out.join("dagger");
    let dagger = dagger_stage(&dagger_dir, &bc_dir, &data, plan, seed)?;
    if dagger.trained {
        // Their init may have changed.
        remove_runs(out, &["grpo", "grpo_closed_loop", "dpo", "dpo_anchored"])?;
    }
    let dagger_figures = crate::dagger_figures(&dagger_dir)?;
    let post_init = best_on_validation(&dagger_dir)?;
    let init_dir = out.join(post_init);
    eprintln!("[demo] GRPO and DPO start from {post_init} (the better of BC and DAgger on the validation routes)");
    let grpo_dir = out.join("grpo");
    let grpo = grpo_stage(&grpo_dir, &init_dir, &data, plan, seed)?;
    let grpo_figures = crate::grpo_figures(&grpo_dir)?;
    let cl_dir = out.join("grpo_closed_loop");
    let grpo_closed_loop = grpo_closed_loop_stage(&cl_dir, &init_dir, plan, seed)?;
    let grpo_closed_loop_figures = crate::grpo_closed_loop_figures(&cl_dir)?;
    let dpo_started = std::time::Instant::now();
    let mut dpo_figures = Vec::new();
    for (name, lambda) in [("dpo", 0.0), ("dpo_anchored", DPO_ANCHOR)] {
        let run = out.join(name);
        dpo_stage(&run, name, lambda, &init_dir, &data, plan, seed)?;
        dpo_figures.push((name, crate::dpo_figures(&run)?));
    }
    let dpo_wall_s = dpo_started.elapsed().as_secs_f64();
    Ok(Runs {
        data,
        vision,
        bc,
        bc_figures,
        dagger,
        dagger_figures,
        post_init,
        grpo,
        grpo_figures,
        grpo_closed_loop,
        grpo_closed_loop_figures,
        dpo_wall_s,
        dpo_figures,
    })
}

fn remove_runs(out: &Path, names: &[&str]) -> Result<()> {
    for stale in names {
        if out.join(stale).exists() {
            std::fs::remove_dir_all(out.join(stale))?;
        }
    }
    Ok(())
}

/// `dagger` when a DAgger round drove the validation routes better than BC (its round 0), else
/// `bc` (the run's last state names its best round).
fn best_on_validation(dagger: &Path) -> Result<&'static str> {
    let dir = pidrive_train::checkpoint::latest(dagger)?.context("the DAgger run has no checkpoint")?;
    let state: pidrive_train::dagger::DaggerState =
        serde_json::from_str(&std::fs::read_to_string(dir.join("state.json"))?)?;
    Ok(if state.best_round.unwrap_or(0) > 0 { "dagger" } else { "bc" })
}

/// DAgger from the BC checkpoint: rounds of closed-loop driving on training routes, the
/// expert's labels, fine-tuning on the aggregate with BC's data.
fn dagger_stage(run: &Path, bc: &Path, data: &Path, plan: &DemoPlan, seed: u64) -> Result<StageRun> {
    let sets = vec![
        format!("init={:?}", bc.display().to_string()),
        format!("data={:?}", data.display().to_string()),
        format!("seed={seed}"),
        format!("rounds={}", plan.dagger_rounds),
        format!("routes_per_round={}", plan.dagger_routes),
        format!("steps_per_round={}", plan.dagger_steps),
        format!("val_routes={}", plan.dagger_val_routes),
        format!("drive_duration_s={:?}", plan.drive_duration_s),
        format!("lr={:?}", plan.dagger_lr),
        format!("warmup_steps={}", plan.dagger_warmup),
        format!("batch_size={}", plan.bc_batch),
        format!("data_parallel={}", plan.bc_data_parallel),
        format!("curvature_loss_weight={:?}", plan.bc_curvature_loss_weight),
        format!("noise_scale={DRIVE_NOISE_SCALE:?}"),
    ];
    let cfg = pidrive_train::dagger::DaggerConfig::resolve(None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: cfg.total_steps(),
        config_toml: cfg.to_toml(),
        reused: "the finished DAgger run".into(),
        training: format!(
            "DAgger from the BC checkpoint, {} rounds of {} training routes and {} steps",
            cfg.rounds, cfg.routes_per_round, cfg.steps_per_round
        ),
    };
    stage.run_or_reuse(|resume| pidrive_train::dagger::train(&cfg, run, resume, None, true).map(drop))
}

/// The synthetic data set, reused when it has the plan's counts, seed, image size and world.
fn synthesise_or_reuse(out: &Path, plan: &DemoPlan, seed: u64) -> Result<PathBuf> {
    let data = out.join("data");
    if data_matches(&data, plan, seed) {
        eprintln!("[demo] reusing the data set in {}", data.display());
        return Ok(data);
    }
    eprintln!(
        "[demo] synthesising {} + {} + {} clips at {} px ({} per episode, {:.0}% recovery)",
        plan.train,
        plan.val,
        plan.test,
        plan.image,
        plan.clips_per_episode,
        100.0 * plan.recovery_fraction
    );
    let cfg = pidrive_sim::SynthConfig {
        camera: pidrive_sim::Camera::new(plan.image, plan.image, 70.0),
        episode: plan.episode(),
        ..Default::default()
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let counts = [("train", plan.train), ("val", plan.val), ("test", plan.test)];
    crate::synth::run(&data, &counts, seed, &cfg, threads, false)?;
    Ok(data)
}

/// Vision pre-training: SigLIP and the projector learn to read the lane ahead and the lead from
/// the image (scene labels); a from-scratch tower trained by BC alone collapses to near-constant
/// tokens (docs/results/bc-camera-2026-12-12.md, bc-vision-2026-12-13.md).
fn vision_stage(run: &Path, plan: &DemoPlan, data_arg: &str, seed: u64) -> Result<StageRun> {
    let sets = vec![
        data_arg.to_string(),
        format!("seed={seed}"),
        format!("steps={}", plan.vision_steps),
        format!("batch_size={}", plan.vision_batch),
        format!("warmup_steps={}", (plan.vision_steps / 10).max(1)),
        format!("eval_every={}", (plan.vision_steps / 4).max(1)),
        format!("save_every={}", (plan.vision_steps / 2).max(1)),
    ];
    let cfg = pidrive_train::vision::VisionPretrainConfig::resolve("tiny", None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: plan.vision_steps,
        config_toml: cfg.to_toml(),
        reused: "the finished vision pre-training".into(),
        training: format!("vision pre-training on scene labels, {} steps × {}", plan.vision_steps, plan.vision_batch),
    };
    stage.run_or_reuse(|resume| pidrive_train::vision::train(&cfg, run, resume, None, true).map(drop))
}

/// Behavior cloning from the pre-trained tower.
fn bc_stage(run: &Path, vision: &Path, plan: &DemoPlan, data_arg: &str, seed: u64) -> Result<StageRun> {
    let sets = vec![
        data_arg.to_string(),
        format!("steps={}", plan.bc_steps),
        format!("batch_size={}", plan.bc_batch),
        format!("seed={seed}"),
        format!("warmup_steps={}", plan.bc_warmup),
        format!("eval_every={}", plan.bc_eval_every),
        // 16 × 8 validation clips: best-by-eval must not be the luck of 32 clips.
        "eval_batches=16".into(),
        format!("save_every={}", plan.bc_save_every),
        format!("data_parallel={}", plan.bc_data_parallel),
        format!("ema_decay={:?}", plan.bc_ema_decay),
        format!("curvature_loss_weight={:?}", plan.bc_curvature_loss_weight),
        // The pre-trained tower stays frozen; the scene loss (a head on the backbone's last
        // prompt token regressing the same labels) makes the backbone gather what the image
        // shows, so the policy drives partly from the camera (bc-vision-2026-12-13.md).
        "freeze_vision=true".into(),
        format!("init_checkpoint={:?}", pidrive_train::vision::model_path(vision)?.display().to_string()),
        "scene_loss_weight=1.0".into(),
    ];
    let cfg = pidrive_train::TrainConfig::resolve("tiny", None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: plan.bc_steps,
        config_toml: cfg.to_toml(),
        reused: "the finished BC run".into(),
        training: format!("behavior cloning, tiny preset, {} steps", plan.bc_steps),
    };
    stage.run_or_reuse(|resume| pidrive_train::bc::train(&cfg, run, resume, None, true).map(drop))
}

/// Flow-GRPO from `init` (the better of BC and DAgger on validation).
fn grpo_stage(run: &Path, init: &Path, data: &Path, plan: &DemoPlan, seed: u64) -> Result<StageRun> {
    let sets = post_sets(init, data, plan.grpo_steps, 4, plan.val, seed);
    let cfg = pidrive_train::grpo::GrpoConfig::resolve(None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: plan.grpo_steps,
        config_toml: cfg.to_toml(),
        reused: "the finished GRPO run".into(),
        training: format!(
            "Flow-GRPO from {}, {} steps of {} scenes × {} candidates",
            init.display(),
            plan.grpo_steps,
            cfg.scenes_per_step,
            cfg.group_size
        ),
    };
    stage.run_or_reuse(|resume| pidrive_train::grpo::train(&cfg, run, resume, None, true).map(drop))
}

/// Closed-loop Flow-GRPO from `init`: returns from its own drives on training routes, the
/// validation routes' strict score picking `best/`.
fn grpo_closed_loop_stage(run: &Path, init: &Path, plan: &DemoPlan, seed: u64) -> Result<StageRun> {
    let sets = vec![
        format!("init={:?}", init.display().to_string()),
        "mode=\"closed_loop\"".into(),
        format!("steps={}", plan.grpo_cl_steps),
        format!("seed={seed}"),
        format!("routes_per_step={}", plan.grpo_cl_routes_per_step),
        format!("group_size={}", plan.grpo_cl_group),
        format!("cl_val_routes={}", plan.grpo_cl_val_routes),
        format!("cl_duration_s={:?}", plan.drive_duration_s),
        format!("cl_drive_noise_scale={:?}", DRIVE_NOISE_SCALE as f64),
        format!("warmup_steps={}", (plan.grpo_cl_steps / 4).max(1)),
        format!("eval_every={}", plan.grpo_cl_steps),
        format!("save_every={}", (plan.grpo_cl_steps / 2).max(1)),
    ];
    let cfg = pidrive_train::grpo::GrpoConfig::resolve(None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: plan.grpo_cl_steps,
        config_toml: cfg.to_toml(),
        reused: "the finished closed-loop GRPO run".into(),
        training: format!(
            "closed-loop Flow-GRPO from {}, {} steps of {} training routes × {} rollouts",
            init.display(),
            plan.grpo_cl_steps,
            cfg.routes_per_step,
            cfg.group_size
        ),
    };
    stage.run_or_reuse(|resume| pidrive_train::grpo::train(&cfg, run, resume, None, true).map(drop))
}

/// One Flow-DPO variant (`lambda`: the imitation anchor's weight) from `init`.
fn dpo_stage(
    run: &Path,
    name: &str,
    lambda: f64,
    init: &Path,
    data: &Path,
    plan: &DemoPlan,
    seed: u64,
) -> Result<StageRun> {
    let mut sets = post_sets(init, data, plan.dpo_steps, 2, plan.val, seed);
    sets.push(format!("anchor_lambda={lambda:?}"));
    let cfg = pidrive_train::dpo::DpoConfig::resolve(None, &sets).map_err(anyhow::Error::msg)?;
    let stage = Stage {
        run,
        steps: plan.dpo_steps,
        config_toml: cfg.to_toml(),
        reused: format!("the finished {name} run"),
        training: format!("Flow-DPO ({name}: λ = {lambda}), safety judge, {} steps", plan.dpo_steps),
    };
    stage.run_or_reuse(|resume| pidrive_train::dpo::train(&cfg, run, resume, None, true).map(drop))
}

/// The open-loop evaluation of every trained model on the test split, at noise scale 1.
fn eval_args(out: &Path, data: &Path, seed: u64) -> crate::eval_cmd::EvalArgs {
    crate::eval_cmd::EvalArgs {
        device: pidrive_model::DeviceSpec::Cpu,
        data: data.to_path_buf(),
        split: "test".into(),
        models: ["bc", "dagger", "grpo", "grpo_closed_loop", "dpo", "dpo_anchored"]
            .iter()
            .map(|name| format!("{name}={}", out.join(name).display()))
            .collect(),
        out: out.join("eval"),
        seed,
        samples: 1,
        limit: None,
        blank_camera: true,
        drop_commands: true,
        save_trajectories: false,
        batch: 16,
        noise_scale: 1.0,
    }
}

/// Closed-loop driving of `models` on the plan's routes, deterministically; `best` (the better
/// of BC and DAgger on validation) also blind, the DPO rows on a subset.
fn drive_args(out: &Path, plan: &DemoPlan, models: &[String], best: &str, seed: u64) -> crate::drive_cmd::DriveArgs {
    crate::drive_cmd::DriveArgs {
        blank_camera: false,
        blank_camera_models: vec![best.to_string()],
        model_routes: ["dpo", "dpo_anchored"]
            .iter()
            .map(|n| format!("{n}={}", plan.dpo_drive_routes))
            .chain([
                format!("{best} (blank camera)={}", plan.blind_drive_routes),
                format!("grpo={}", plan.grpo_drive_routes),
                format!("grpo_closed_loop={}", plan.grpo_cl_drive_routes),
            ])
            .collect(),
        device: pidrive_model::DeviceSpec::Cpu,
        models: models.to_vec(),
        routes: plan.drive_routes,
        seed,
        split: pidrive_eval::closed_loop::RouteSplit::Test,
        rate: 10.0,
        duration: plan.bench_duration_s,
        animate: 2,
        out: out.join("drive"),
        noise_scale: DRIVE_NOISE_SCALE,
    }
}

/// `OUT/REPORT.md`: what ran and how long, both open-loop tables, the closed loop and every figure
/// (paths relative to OUT).
fn report_markdown(
    out: &Path,
    plan: &DemoPlan,
    quick: bool,
    seed: u64,
    runs: &Runs,
    total_s: f64,
    drive_wall_s: f64,
) -> Result<String> {
    let eval_md = std::fs::read_to_string(out.join("eval/REPORT.md"))?.replace("](figure2_", "](eval/figure2_");
    let det_md = std::fs::read_to_string(out.join("eval_deterministic/REPORT.md"))?
        .replace("](figure2_", "](eval_deterministic/figure2_");
    let mut md = report_header(plan, quick, seed, runs, total_s);
    md.push_str(&eval_md);
    md.push_str("\n## The same models, deterministic (noise scale 0)\n\n");
    md.push_str(&det_md);
    let drive_md = std::fs::read_to_string(out.join("drive/REPORT.md"))?;
    md.push_str(&format!(
        "\n**Closed loop** ({:.1} min; the DPO rows drive the first {} routes, GRPO, closed-loop GRPO and `{} \
         (blank camera)` the first {}, {} and {}: subsets, for time): {drive_md}\nAnimations (camera beside \
         top-down): {}\n",
        drive_wall_s / 60.0,
        plan.dpo_drive_routes,
        runs.post_init,
        plan.grpo_drive_routes,
        plan.grpo_cl_drive_routes,
        plan.blind_drive_routes,
        animation_links(&out.join("drive"))?
    ));
    md.push_str("\n**Figure 1: BC flow-matching loss**\n\n");
    push_figures(&mut md, &runs.bc_figures, "", "")?;
    md.push_str("\n**DAgger: closed-loop validation after each round (round 0: BC), fine-tuning loss**\n\n");
    push_figures(&mut md, &runs.dagger_figures, "dagger ", "dagger/")?;
    md.push_str("\n**GRPO: rollout reward terms, KL to BC and clip fraction, validation curves**\n\n");
    push_figures(&mut md, &runs.grpo_figures, "grpo ", "grpo/")?;
    md.push_str("\n**Closed-loop GRPO: rollout returns, KL and clip fraction, validation routes**\n\n");
    push_figures(&mut md, &runs.grpo_closed_loop_figures, "grpo_closed_loop ", "grpo_closed_loop/")?;
    for (run, figs) in &runs.dpo_figures {
        md.push_str(&format!(
            "\n**{run}: L_FM(a⁺), L_FM(a⁻) under policy and reference, margin, anchor; validation**\n\n"
        ));
        push_figures(&mut md, figs, &format!("{run} "), &format!("{run}/"))?;
    }
    Ok(md)
}

/// The report's first paragraphs: the command, the stage times and the recipe.
fn report_header(plan: &DemoPlan, quick: bool, seed: u64, runs: &Runs, total_s: f64) -> String {
    format!(
        "# π-Drive demo report\n\nCommand: `pidrive demo{}` · {} · total wall time {:.1} min (vision pre-training \
         {:.1} min, BC stage {:.1} min, DAgger {:.1} min, GRPO {:.1} min, closed-loop GRPO {:.1} min, DPO {:.1} min) on \
         {} cores.\n\n\
         Data: the embedded synthetic world, {} train / {} val / {} test clips at {} px (seed {seed}), cut {} per \
         scenario episode at t0s spread over 1.5–16.5 s, {:.0}% of them recovery clips (the expert drifted off its \
         line before t0; its recovery is the label). \
         Model: the `tiny` π0.5 preset; SigLIP and the projector pre-trained for {} steps × {} to \
         regress scene labels from the image (lane ahead, lead vehicle), then behavior cloning \
         for {} steps × {} from it (number-coded state tokens, the pre-trained SigLIP frozen, \
         scene loss on the backbone's last prompt token, curvature loss weight {}, weight \
         average {}); then DAgger from BC: {} rounds of {} closed-loop training routes driven by the \
         β-mixture of expert and policy (β = 0.5, halved each round), every second visited state labelled \
         by the expert from a copy of the world, {} fine-tuning steps per round on the aggregate with BC's \
         data (peak learning rate {}, {} warm-up steps), the best round on {} validation routes kept \
         (round 0 is BC). Flow-GRPO for {} steps and the \
         DPO ablation for {} steps start from **{}** (the better of BC and DAgger on the validation routes) with the \
         built-in safety judge, naive (`dpo`, λ = 0) and with the imitation anchor (`dpo_anchored`, \
         λ = {DPO_ANCHOR}). Closed-loop GRPO (`grpo_closed_loop`) starts from the same policy: {} steps, each \
         driving {} training routes {} times at noise scale {DRIVE_NOISE_SCALE} + {} exploration, returns from \
         the strict score's terms, advantages per route group. The GRPO and DPO rows are each run's \
         best-by-validation-reward checkpoint, closed-loop GRPO's its best on {} validation routes, \
         the DAgger row its best round on the validation routes. \
         Every table below is on the **test** split and the **test** routes (recipes are chosen on \
         validation). Machine: {}.\n\n",
        if quick { " --quick" } else { "" },
        utc_now(),
        total_s / 60.0,
        runs.vision.wall_s / 60.0,
        runs.bc.wall_s / 60.0,
        runs.dagger.wall_s / 60.0,
        runs.grpo.wall_s / 60.0,
        runs.grpo_closed_loop.wall_s / 60.0,
        runs.dpo_wall_s / 60.0,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        plan.train,
        plan.val,
        plan.test,
        plan.image,
        plan.clips_per_episode,
        100.0 * plan.recovery_fraction,
        plan.vision_steps,
        plan.vision_batch,
        plan.bc_steps,
        plan.bc_batch,
        plan.bc_curvature_loss_weight,
        if plan.bc_ema_decay > 0.0 { format!("{}", plan.bc_ema_decay) } else { "off".into() },
        plan.dagger_rounds,
        plan.dagger_routes,
        plan.dagger_steps,
        plan.dagger_lr,
        plan.dagger_warmup,
        plan.dagger_val_routes,
        plan.grpo_steps,
        plan.dpo_steps,
        runs.post_init,
        plan.grpo_cl_steps,
        plan.grpo_cl_routes_per_step,
        plan.grpo_cl_group,
        pidrive_train::grpo::GrpoConfig::default().cl_exploration_sigma,
        plan.grpo_cl_val_routes,
        pidrive_eval::machine()
    )
}

/// The date and time in UTC, as `date -u` prints it ("" where it cannot run).
fn utc_now() -> String {
    std::process::Command::new("date")
        .arg("-u")
        .arg("+%F %TZ")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// Links to the GIFs in the drive folder, sorted.
fn animation_links(drive: &Path) -> Result<String> {
    let names: std::collections::BTreeSet<String> = std::fs::read_dir(drive)?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".gif"))
        .collect();
    Ok(names.iter().map(|n| format!("[{n}](drive/{n})")).collect::<Vec<_>>().join(", "))
}

/// Appends an image line per figure: alt text `alt_prefix` + name, path `dir` + name.
fn push_figures(md: &mut String, figures: &[PathBuf], alt_prefix: &str, dir: &str) -> Result<()> {
    for f in figures {
        let name: PathBuf = f.file_name().context("figure name")?.into();
        md.push_str(&format!("![{alt_prefix}{}]({dir}{})\n", name.display(), name.display()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::finished;

    fn run_with(root: &std::path::Path, config: &str, step: u64) -> std::path::PathBuf {
        let run = root.join("stage");
        let dir = run.join("checkpoints/step-000002");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.toml"), config).unwrap();
        std::fs::write(dir.join("state.json"), format!("{{\"step\": {step}}}")).unwrap();
        std::fs::write(run.join("latest"), "checkpoints/step-000002").unwrap();
        run
    }

    #[test]
    fn a_stage_is_reused_only_when_finished_with_the_same_config() {
        let tmp = tempfile::tempdir().unwrap();
        let run = run_with(tmp.path(), "steps = 2\n", 2);
        assert!(finished(&run, 2, "steps = 2\n").unwrap());
        // Not finished yet: kept for resuming.
        assert!(!finished(&run, 4, "steps = 2\n").unwrap());
        assert!(run.exists());
        // Another config: neither reusable nor resumable, so removed.
        assert!(!finished(&run, 2, "steps = 2\nfreeze_vision = true\n").unwrap());
        assert!(!run.exists());
        // Nothing there yet.
        assert!(!finished(&run, 2, "steps = 2\n").unwrap());
    }
}
