//! `pidrive`: the command line. Argument parsing and glue only; the work lives in the crates.

mod bench;
mod bench_rollout;
mod bench_serve;
mod demo;
mod drive_cmd;
mod eval_cmd;
mod import_cmd;
mod model_cmd;
mod serve_cmd;
mod serve_load;
mod synth;

use anyhow::{Context, Result, bail};

/// mimalloc instead of glibc's malloc: burn's CPU backend allocates a fresh buffer for nearly
/// every op, and glibc returns those pages to the kernel and faults them back in
/// (benches/results/2026-12-13-model.md has the measurement).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// mimalloc v3's index of `mi_option_purge_delay` (`include/mimalloc.h`'s `mi_option_e`;
/// libmimalloc-sys exports no constant for it). A test checks it against the documented default.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory in the process instead of giving it back to the kernel a second later: a
/// training step frees and re-allocates the same buffers every few hundred milliseconds, and
/// each give-back costs a page fault and the zeroing of a 2 MiB page on re-use (the model
/// benchmark files of 2026-12-13 measure it). The resident size stays at its peak.
fn keep_freed_memory() {
    // SAFETY: sets one entry of mimalloc's option table, before any other thread exists.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

#[derive(Parser)]
#[command(
    name = "pidrive",
    version,
    about = "π-Drive: a π0.5 flow-matching VLA as a real-time single-camera driving policy"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: synthesise the data, train BC, evaluate, write OUT/REPORT.md.
    Demo {
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        /// A small version (about 2 minutes on two cores): the CI smoke test.
        #[arg(long)]
        quick: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Synthesise the embedded default data set: train/val/test Parquet shards.
    Synth(SynthArgs),
    /// Import a real data set into shards: `pai` (NVIDIA PhysicalAI-Autonomous-Vehicles).
    Import {
        #[command(subcommand)]
        command: ImportCommand,
    },
    /// Training: behavior cloning (`bc`), vision pre-training (`vision`), Flow-GRPO (`grpo`), Flow-DPO (`dpo`).
    Train {
        #[command(subcommand)]
        command: TrainCommand,
    },
    /// Closed-loop driving in the synthetic world: expert, constant velocity and the models on
    /// the seeded benchmark routes (route completion, infractions, driving score).
    Drive(drive_cmd::DriveArgs),
    /// Open-loop evaluation: Tables 1–2, sub-scores, per-clip CSV, Figure 2.
    Eval(eval_cmd::EvalArgs),
    /// Serve a policy over openpi's websocket protocol (openpi_client's WebsocketClientPolicy).
    Serve(serve_cmd::ServeArgs),
    /// Figure 1 of the paper for a run: train and eval loss, linear and log scale.
    Plot { run: PathBuf },
    /// Model utilities: parity with the PyTorch reference, parameter counts.
    Model {
        #[command(subcommand)]
        command: model_cmd::ModelCommand,
    },
    /// Benchmarks; results are appended to a file under benches/results/.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
    /// Draw a clip's camera frame beside a top-down view of road, agents, history and future.
    Preview {
        /// A data set directory written by `pidrive synth`.
        dir: PathBuf,
        #[arg(long)]
        clip: String,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(clap::Args)]
struct SynthArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 2000)]
    train: usize,
    #[arg(long, default_value_t = 200)]
    val: usize,
    #[arg(long, default_value_t = 200)]
    test: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera image width and height in pixels.
    #[arg(long, default_value_t = 224)]
    width: u32,
    #[arg(long, default_value_t = 224)]
    height: u32,
    /// Horizontal field of view, degrees.
    #[arg(long, default_value_t = 70.0)]
    fov: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Print the data set's statistics (also written to OUT/stats.json).
    #[arg(long)]
    stats: bool,
    /// Clips cut from one scenario episode, at t0s spread over its whole timeline (1: one clip
    /// per scenario at 3.5 s, as world version 2 cut them).
    #[arg(long, default_value_t = 8)]
    clips_per_episode: usize,
    /// Fraction of clips whose state at t0 the expert was made to drift into (offset, heading,
    /// speed), labelled with its recovery.
    #[arg(long, default_value_t = 0.25)]
    recovery_fraction: f64,
    /// Of the clips whose t0 comes while the ego closes on a leader, the fraction cut as late
    /// brakes: the expert does not see the leader until t0, and its braking from there is the
    /// label (besides `--recovery-fraction`; off by default, docs/results/braking-2026-12-18.md).
    #[arg(long, default_value_t = 0.0)]
    late_brake_fraction: f64,
    /// Also store the camera frame 1 s before each t0 (`prev_image_png`), the second image
    /// of a two-frame policy (`pidrive train bc --set num_images=2`).
    #[arg(long)]
    prev_frame: bool,
}

#[derive(Subcommand)]
enum ImportCommand {
    /// NVIDIA PhysicalAI-AV from a local copy in the devkit's layout (README: Importing PhysicalAI-AV).
    Pai(import_cmd::PaiArgs),
}

/// The arguments every trainer shares.
#[derive(clap::Args)]
struct RunArgs {
    /// A TOML file of overrides (keys as in the saved config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// `key=value` overrides, applied last (values in TOML syntax, e.g. `--set steps=500`).
    #[arg(long = "set")]
    sets: Vec<String>,
    /// The run directory (checkpoints, metrics.jsonl, figures).
    #[arg(long)]
    out: PathBuf,
    /// Continue from the run's latest checkpoint.
    #[arg(long)]
    resume: bool,
}

#[derive(Subcommand)]
enum TrainCommand {
    /// Behavior cloning with the flow-matching loss (paper §3.1).
    Bc {
        /// Model and training preset: debug, tiny, small, pi05.
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Vision pre-training: SigLIP and the projector regress the scene labels (lane ahead, lead
    /// vehicle) from the image; the written model is BC's `init_checkpoint`.
    Vision {
        /// Model preset: debug, tiny, small, pi05.
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[command(flatten)]
        run: RunArgs,
    },
    /// The Flow-DPO ablation from a BC checkpoint with a pluggable judge (paper §3.2.2).
    Dpo {
        /// The BC checkpoint (or run directory): start, frozen reference and candidate source.
        #[arg(long)]
        init: PathBuf,
        /// `safety` (built in, the config's default) or `http` (an OpenAI-compatible vision
        /// endpoint, see --judge-url).
        #[arg(long)]
        judge: Option<String>,
        /// `http` judge: base URL, e.g. http://127.0.0.1:8000/v1 (`/chat/completions` is appended).
        #[arg(long)]
        judge_url: Option<String>,
        /// `http` judge: the model name sent in the request.
        #[arg(long)]
        judge_model: Option<String>,
        /// The imitation anchor λ (0: naive DPO; the config's `anchor_lambda`).
        #[arg(long)]
        anchor: Option<f64>,
        /// The data set (default: the config's `data`).
        #[arg(long)]
        data: Option<PathBuf>,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Flow-GRPO post-training from a BC checkpoint (paper §3.2.1).
    Grpo {
        /// The BC checkpoint (or run directory) to start from; also the frozen KL reference.
        #[arg(long)]
        init: PathBuf,
        /// The data set (default: the config's `data`).
        #[arg(long)]
        data: Option<PathBuf>,
        #[command(flatten)]
        run: RunArgs,
    },
    /// DAgger with the world's expert from a BC checkpoint: rounds of closed-loop driving on
    /// training routes, the expert's labels of the visited states, fine-tuning on the aggregate.
    Dagger {
        /// The BC checkpoint (or run directory) to start from.
        #[arg(long)]
        init: PathBuf,
        /// The BC data set whose train split is aggregated (default: the config's `data`).
        #[arg(long)]
        data: Option<PathBuf>,
        #[command(flatten)]
        run: RunArgs,
    },
}

fn main() -> Result<()> {
    keep_freed_memory();
    pidrive_model::host_matmul::init_pool();
    match Cli::parse().command {
        // The server's model calls come from its own threads (and go to the pool themselves);
        // the benchmarks time what each path does on its own.
        Command::Serve(args) => serve_cmd::run(&args),
        Command::Bench { command } => bench::run(command),
        // Everything else runs on a worker of the host kernels' pool, so every product and
        // attention it calls splits its work with the other worker instead of handing all of
        // it over and sleeping until it is done (DESIGN.md §3, "host kernels").
        command => pidrive_model::host_matmul::on_pool(move || run(command)),
    }
}

/// One command, on the host kernels' pool.
fn run(command: Command) -> Result<()> {
    match command {
        Command::Demo { out, quick, seed } => demo::run(&out, quick, seed)?,
        Command::Synth(args) => synth_cmd(&args)?,
        Command::Import { command: ImportCommand::Pai(args) } => import_pai(&args)?,
        Command::Train { command } => train_cmd(command)?,
        Command::Drive(args) => {
            drive_cmd::run(&args)?;
            println!("{}", std::fs::read_to_string(args.out.join("REPORT.md"))?);
        }
        Command::Eval(args) => {
            eval_cmd::run(&args)?;
            println!("{}", std::fs::read_to_string(args.out.join("REPORT.md"))?);
        }
        Command::Serve(args) => serve_cmd::run(&args)?,
        Command::Plot { run } => plot(&run)?,
        Command::Model { command } => model_cmd::run(command)?,
        Command::Bench { command } => bench::run(command)?,
        Command::Preview { dir, clip, out } => preview(&dir, &clip, &out)?,
    }
    Ok(())
}

/// `pidrive synth`.
fn synth_cmd(a: &SynthArgs) -> Result<()> {
    use pidrive_core::range::{Range, check_count};
    let checked = check_count("--width", a.width as usize, 8, 2048)
        .and_then(|_| check_count("--height", a.height as usize, 8, 2048))
        .and_then(|_| Range::closed(10.0, 150.0).check("--fov", a.fov))
        .and_then(|_| check_count("--clips-per-episode", a.clips_per_episode, 1, 64))
        .and_then(|_| Range::UNIT.check("--recovery-fraction", a.recovery_fraction))
        .and_then(|_| Range::UNIT.check("--late-brake-fraction", a.late_brake_fraction));
    checked.map_err(anyhow::Error::msg)?;
    let episode = pidrive_sim::EpisodeConfig {
        clips_per_episode: a.clips_per_episode,
        recovery_fraction: a.recovery_fraction,
        recovery: pidrive_sim::RecoveryConfig { late_brake_fraction: a.late_brake_fraction, ..Default::default() },
        ..Default::default()
    };
    let cfg = pidrive_sim::SynthConfig {
        camera: pidrive_sim::Camera::new(a.width, a.height, a.fov),
        episode,
        prev_frame: a.prev_frame,
        ..Default::default()
    };
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let t = std::time::Instant::now();
    let counts = [("train", a.train), ("val", a.val), ("test", a.test)];
    let st = synth::run(&a.out, &counts, a.seed, &cfg, threads, a.stats)?;
    let secs = t.elapsed().as_secs_f64();
    println!("wrote {} clips to {} in {secs:.1} s ({:.0} clips/s)", st.clips, a.out.display(), st.clips as f64 / secs);
    Ok(())
}

/// `pidrive import pai`.
fn import_pai(args: &import_cmd::PaiArgs) -> Result<()> {
    let s = import_cmd::run(args)?;
    println!("{}", serde_json::to_string_pretty(&s)?);
    println!(
        "imported {} of {} planned clips ({} failed: {}/failures.jsonl; {} without local chunks) into {} \
         samples; {:.2} clips/s this run",
        s.clips_imported,
        s.clips_planned,
        s.clips_failed,
        args.out.display(),
        s.clips_without_local_chunks,
        s.samples,
        s.clips_per_s
    );
    Ok(())
}

/// `pidrive train bc | vision | grpo | dpo`: the run, its figures and its summary.
fn train_cmd(command: TrainCommand) -> Result<()> {
    let summary = match command {
        TrainCommand::Bc { preset, run: RunArgs { config, sets, out, resume } } => {
            let cfg =
                pidrive_train::TrainConfig::resolve(&preset, config.as_deref(), &sets).map_err(anyhow::Error::msg)?;
            let summary = pidrive_train::bc::train(&cfg, &out, resume, None, true)?;
            pidrive_viz::plot_losses(&out.join("metrics.jsonl"), &out)?;
            serde_json::to_string_pretty(&summary)?
        }
        TrainCommand::Vision { preset, run: RunArgs { config, sets, out, resume } } => {
            let cfg = pidrive_train::vision::VisionPretrainConfig::resolve(&preset, config.as_deref(), &sets)
                .map_err(anyhow::Error::msg)?;
            let summary = pidrive_train::vision::train(&cfg, &out, resume, None, true)?;
            pidrive_viz::plot_losses(&out.join("metrics.jsonl"), &out)?;
            let model = pidrive_train::vision::model_path(&out)?;
            format!("{}\nmodel (BC's init_checkpoint): {}", serde_json::to_string_pretty(&summary)?, model.display())
        }
        TrainCommand::Grpo { init, data, run: RunArgs { config, sets, out, resume } } => {
            let mut all = vec![format!("init={}", toml_string(&init))];
            if let Some(d) = data {
                all.push(format!("data={}", toml_string(&d)));
            }
            all.extend(sets);
            let cfg = pidrive_train::grpo::GrpoConfig::resolve(config.as_deref(), &all).map_err(anyhow::Error::msg)?;
            let summary = pidrive_train::grpo::train(&cfg, &out, resume, None, true)?;
            if cfg.closed_loop() {
                grpo_closed_loop_figures(&out)?
            } else {
                grpo_figures(&out)?
            };
            serde_json::to_string_pretty(&summary)?
        }
        TrainCommand::Dagger { init, data, run: RunArgs { config, sets, out, resume } } => {
            let mut all = vec![format!("init={}", toml_string(&init))];
            if let Some(d) = data {
                all.push(format!("data={}", toml_string(&d)));
            }
            all.extend(sets);
            let cfg =
                pidrive_train::dagger::DaggerConfig::resolve(config.as_deref(), &all).map_err(anyhow::Error::msg)?;
            let summary = pidrive_train::dagger::train(&cfg, &out, resume, None, true)?;
            dagger_figures(&out)?;
            serde_json::to_string_pretty(&summary)?
        }
        TrainCommand::Dpo {
            init,
            judge,
            judge_url,
            judge_model,
            anchor,
            data,
            run: RunArgs { config, sets, out, resume },
        } => {
            let mut all = vec![format!("init={}", toml_string(&init))];
            if let Some(j) = judge {
                all.push(format!("judge={}", toml_quote(&j)));
            }
            if let Some(d) = data {
                all.push(format!("data={}", toml_string(&d)));
            }
            for (key, value) in [("judge_url", judge_url), ("judge_model", judge_model)] {
                if let Some(v) = value {
                    all.push(format!("{key}={}", toml_quote(&v)));
                }
            }
            if let Some(l) = anchor {
                all.push(format!("anchor_lambda={l:?}"));
            }
            all.extend(sets);
            let cfg = pidrive_train::dpo::DpoConfig::resolve(config.as_deref(), &all).map_err(anyhow::Error::msg)?;
            let summary = pidrive_train::dpo::train(&cfg, &out, resume, None, true)?;
            dpo_figures(&out)?;
            serde_json::to_string_pretty(&summary)?
        }
    };
    println!("{summary}");
    Ok(())
}

/// `pidrive plot`: a run's figures, by what its metrics hold (closed-loop or open-loop GRPO,
/// DPO, or a loss curve).
fn plot(run: &std::path::Path) -> Result<()> {
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl"))
        .with_context(|| format!("{}/metrics.jsonl", run.display()))?;
    let written = if metrics.contains("\"cl/driving_score\"") {
        grpo_closed_loop_figures(run)?
    } else if metrics.contains("\"reward/total\"") {
        grpo_figures(run)?
    } else if metrics.contains("\"dpo/margin\"") || metrics.contains("\"judge/pairs\"") {
        dpo_figures(run)?
    } else {
        pidrive_viz::plot_losses(&run.join("metrics.jsonl"), run)?
    };
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `pidrive preview`: the clip's picture, from whichever split holds it.
fn preview(dir: &std::path::Path, clip: &str, out: &std::path::Path) -> Result<()> {
    let manifest = pidrive_data::Manifest::load(dir)?;
    for split in manifest.splits.keys() {
        let reader = pidrive_data::SplitReader::open(dir, split)?;
        if let Some(sample) = reader.find(clip)? {
            pidrive_viz::preview(&sample, out).with_context(|| format!("drawing {}", out.display()))?;
            println!("wrote {}", out.display());
            return Ok(());
        }
    }
    bail!("clip {clip:?} not found in {}", dir.display());
}

/// A path as a TOML string literal (for `--set`).
fn toml_string(path: &std::path::Path) -> String {
    toml_quote(&path.display().to_string())
}

fn toml_quote(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

/// The figures that have data; a figure without any (a run too short to evaluate, a DPO run whose
/// every scene was skipped) is reported and left out, any other drawing error is an error.
fn figures_with_data(figures: Vec<Result<PathBuf, pidrive_viz::VizError>>) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for f in figures {
        match f {
            Ok(p) => out.push(p),
            Err(e @ pidrive_viz::VizError::NoData { .. }) => eprintln!("not drawn: {e}"),
            Err(e) => return Err(e.into()),
        }
    }
    Ok(out)
}

/// A GRPO run's figures: the reward terms, KL and clip fraction, and the validation curves.
pub fn grpo_figures(run: &std::path::Path) -> Result<Vec<PathBuf>> {
    let metrics = run.join("metrics.jsonl");
    let terms =
        ["reward/total", "reward/dac", "reward/ttc", "reward/comfort", "reward/progress", "reward/cmd", "reward/ref"];
    figures_with_data(vec![
        pidrive_viz::plot_series(&metrics, &run.join("reward_terms.png"), "GRPO rollout reward terms", &terms),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("kl_clip.png"),
            "GRPO: KL to BC, clip fraction, |log r|",
            &["grpo/kl", "grpo/clip_frac", "grpo/max_abs_log_ratio", "train/grad_norm"],
        ),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("eval.png"),
            "GRPO validation (fixed seed)",
            &["eval/ade", "eval/reward", "eval/jerk_rms_ratio", "eval/command_match"],
        ),
    ])
}

/// A closed-loop GRPO run's figures: the rollouts' return and strict-score terms
/// (`returns.png`), KL and clipping (`kl_clip.png`), the validation routes' score (`eval.png`).
pub fn grpo_closed_loop_figures(run: &std::path::Path) -> Result<Vec<PathBuf>> {
    let metrics = run.join("metrics.jsonl");
    figures_with_data(vec![
        pidrive_viz::plot_series(
            &metrics,
            &run.join("returns.png"),
            "Closed-loop GRPO rollouts: return and its terms",
            &["reward/total", "cl/driving_score", "cl/route_completion", "cl/collision", "cl/off_road"],
        ),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("kl_clip.png"),
            "Closed-loop GRPO: KL to the init, clip fraction, |log r|",
            &["grpo/kl", "grpo/clip_frac", "grpo/max_abs_log_ratio", "train/grad_norm"],
        ),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("eval.png"),
            "Closed-loop GRPO: validation routes",
            &["eval/driving_score", "eval/route_completion", "eval/collision", "eval/off_road", "eval/timeout"],
        ),
    ])
}

/// A DAgger run's figures: the closed-loop validation per round (`eval.png`: strict driving
/// score, route completion, collisions, off-road) and the fine-tuning loss (`loss.png`).
pub fn dagger_figures(run: &std::path::Path) -> Result<Vec<PathBuf>> {
    let metrics = run.join("metrics.jsonl");
    figures_with_data(vec![
        pidrive_viz::plot_series(
            &metrics,
            &run.join("eval.png"),
            "DAgger: closed-loop validation after each round (x: fine-tuning step)",
            &["eval/driving_score", "eval/route_completion", "eval/collision_vehicle", "eval/off_road", "eval/timeout"],
        ),
        pidrive_viz::plot_series(&metrics, &run.join("loss.png"), "DAgger fine-tuning", &["train/loss"]),
    ])
}

/// A DPO run's figures: the surrogate losses of a⁺ and a⁻ under policy and reference, the margin
/// and the anchor (`lfm.png`), and the validation curves (`eval.png`).
pub fn dpo_figures(run: &std::path::Path) -> Result<Vec<PathBuf>> {
    let metrics = run.join("metrics.jsonl");
    // The paper's failure mode in one picture: how far the policy's L_FM of a⁺ and of a⁻ moved
    // from the reference's on the same draws (per step, and its running mean).
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&metrics)
        .with_context(|| metrics.display().to_string())?
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let shift = |pol: &str, refk: &str| -> Vec<(f64, f64)> {
        rows.iter().filter_map(|r| Some((r["step"].as_f64()?, r[pol].as_f64()? - r[refk].as_f64()?))).collect()
    };
    let running = |pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
        let mut sum = 0.0;
        pts.iter()
            .enumerate()
            .map(|(i, (x, y))| {
                sum += y;
                (*x, sum / (i + 1) as f64)
            })
            .collect()
    };
    let (pos, neg) = (shift("lfm/pos_policy", "lfm/pos_ref"), shift("lfm/neg_policy", "lfm/neg_ref"));
    let shift_series = vec![
        ("L_FM(a+) policy − reference".to_string(), pos.clone()),
        ("L_FM(a−) policy − reference".to_string(), neg.clone()),
        ("running mean, a+".to_string(), running(&pos)),
        ("running mean, a−".to_string(), running(&neg)),
    ];
    figures_with_data(vec![
        pidrive_viz::plot_points(
            &run.join("lfm_shift.png"),
            "DPO: does the margin come from lowering L_FM(a+) or inflating L_FM(a-)?",
            &shift_series,
        ),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("lfm.png"),
            "DPO: L_FM of a+ and a- under policy and reference, margin, anchor",
            &["lfm/pos_policy", "lfm/neg_policy", "lfm/pos_ref", "lfm/neg_ref", "dpo/margin", "anchor/loss"],
        ),
        pidrive_viz::plot_series(
            &metrics,
            &run.join("eval.png"),
            "DPO validation (fixed seed)",
            &["eval/ade", "eval/reward", "eval/jerk_rms_ratio", "eval/command_match"],
        ),
    ])
}

#[cfg(test)]
mod tests {
    /// The hard-coded option index is purge_delay's: v3's documented default (1000 ms) until set.
    #[test]
    fn the_purge_delay_index_is_mimallocs() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return; // the environment overrides the default this test reads
        }
        // SAFETY: reads one entry of mimalloc's option table.
        assert_eq!(unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) }, 1000);
        super::keep_freed_memory();
        assert_eq!(unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) }, -1);
    }
}
