//! `pidrive eval`: glue between the shards, the policies and `pidrive-eval`.

use anyhow::{Context, Result};
use clap::Args;
use pidrive_core::sample::Sample;
use pidrive_eval::{Ablation, ClipResult, EvalClip, Predictor, Report, csv, evaluate, markdown};
use pidrive_model::policy::{load_policy, sample_frames};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Args, Clone)]
pub struct EvalArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// The split evaluated: `val` (development; the default) or `test` (final reports only).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// `NAME=CHECKPOINT` (a checkpoint or run directory), repeatable.
    #[arg(long = "model")]
    pub models: Vec<String>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Draws per clip: the first is the reported rollout, all give minADE.
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    /// Only the first N clips.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Also evaluate every model with a black camera (`NAME (blank camera)`).
    #[arg(long)]
    pub blank_camera: bool,
    /// Also evaluate every model with every command replaced by `drive` (`NAME (no command)`).
    #[arg(long)]
    pub drop_commands: bool,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Also write every predicted path (`trajectories.jsonl`: model, clip_id, x, y, heading).
    #[arg(long)]
    pub save_trajectories: bool,
    /// Sampling temperature of every policy: the flow starts from this × the seeded standard
    /// normal draw (1: the model's own distribution; 0: one deterministic chunk per clip).
    #[arg(long, default_value_t = 1.0)]
    pub noise_scale: f32,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: pidrive_model::DeviceSpec,
}

/// A `--noise-scale` value, checked: finite and not negative.
pub fn noise_scale(x: f32) -> Result<f32> {
    anyhow::ensure!(x.is_finite() && x >= 0.0, "--noise-scale must be a finite number ≥ 0, got {x}");
    Ok(x)
}

fn prepare(samples: &[Sample], size: usize) -> Result<Vec<EvalClip>> {
    samples
        .iter()
        .map(|s| {
            let (rgb, prev_rgb) = sample_frames(s, size)?;
            Ok(EvalClip { sample: s.clone(), rgb, prev_rgb })
        })
        .collect()
}

/// Clips for Figure 2: a night right turn, a day left turn, and a sharp bend (first of each).
fn figure_clips(samples: &[Sample]) -> Vec<(&'static str, &'static str, usize)> {
    let mut out = Vec::new();
    let pick = |pred: &dyn Fn(&Sample) -> bool| samples.iter().position(pred);
    if let Some(i) = pick(&|s| s.command.as_str() == "turn right" && s.is_night) {
        out.push(("night_right_turn", "night right turn", i));
    }
    if let Some(i) = pick(&|s| s.command.as_str() == "turn left" && !s.is_night) {
        out.push(("day_left_turn", "day left turn", i));
    }
    if let Some(i) = pick(&|s| s.scenario == "bend") {
        out.push(("bend", "bend (follow lane)", i));
    }
    out
}

pub fn run(args: &EvalArgs) -> Result<Report> {
    pidrive_core::range::check_count("--batch", args.batch, 1, 4096)
        .and_then(|_| pidrive_core::range::check_count("--samples", args.samples, 1, 1024))
        .map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(&args.out)?;
    let reader = pidrive_data::SplitReader::open(&args.data, &args.split)?;
    let mut samples: Vec<Sample> = reader.iter().collect::<Result<_, _>>()?;
    if let Some(l) = args.limit {
        samples.truncate(l);
    }
    anyhow::ensure!(!samples.is_empty(), "no clips in {} split {}", args.data.display(), args.split);
    let scale = noise_scale(args.noise_scale)?;
    let device = args.device.device().map_err(anyhow::Error::msg)?;
    let mut rows: Vec<(String, Vec<ClipResult>)> = Vec::new();
    let mut summaries = BTreeMap::new();
    let mut order = Vec::new();
    // Baselines need no image.
    let bare: Vec<EvalClip> =
        samples.iter().map(|s| EvalClip { sample: s.clone(), rgb: vec![], prev_rgb: None }).collect();
    for spec in &args.models {
        let (name, path) =
            spec.split_once('=').with_context(|| format!("--model {spec:?}: expected NAME=CHECKPOINT"))?;
        let mut policy = load_policy(Path::new(path), &device).with_context(|| format!("model {name}"))?;
        policy.noise_scale = scale;
        let clips = prepare(&samples, policy.model.cfg.vision.image_size)?;
        let mut variants = vec![(name.to_string(), Ablation::default())];
        if args.blank_camera {
            variants.push((format!("{name} (blank camera)"), Ablation { blank_camera: true, drop_commands: false }));
        }
        if args.drop_commands {
            variants.push((format!("{name} (no command)"), Ablation { blank_camera: false, drop_commands: true }));
        }
        for (vname, ablation) in variants {
            eprintln!("evaluating {vname} on {} clips", clips.len());
            let (results, summary) = evaluate(
                &Predictor::Policy { policy: &policy, ablation },
                &clips,
                args.seed,
                args.samples,
                args.batch,
                &device,
            )?;
            summaries.insert(vname.clone(), summary);
            order.push(vname.clone());
            rows.push((vname, results));
        }
    }
    for (name, p) in [
        ("constant_velocity", Predictor::ConstantVelocity),
        ("constant_curvature", Predictor::ConstantCurvature),
        ("ground_truth", Predictor::GroundTruth),
    ] {
        let (results, summary) = evaluate(&p, &bare, args.seed, 1, args.batch, &device)?;
        summaries.insert(name.to_string(), summary);
        order.push(name.to_string());
        rows.push((name.to_string(), results));
    }
    let report = Report {
        n_clips: samples.len(),
        seed: args.seed,
        split: args.split.clone(),
        samples: args.samples,
        noise_scale: scale,
        models: summaries,
    };
    std::fs::write(args.out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    std::fs::write(args.out.join("per_clip.csv"), csv(&rows))?;
    if args.save_trajectories {
        let mut text = String::new();
        for (name, results) in &rows {
            for r in results {
                let line = serde_json::json!({
                    "model": name,
                    "clip_id": r.clip_id,
                    "x": r.trajectory.iter().map(|p| p.x).collect::<Vec<_>>(),
                    "y": r.trajectory.iter().map(|p| p.y).collect::<Vec<_>>(),
                    "heading": r.trajectory.iter().map(|p| p.heading).collect::<Vec<_>>(),
                });
                text.push_str(&line.to_string());
                text.push('\n');
            }
        }
        std::fs::write(args.out.join("trajectories.jsonl"), text)?;
    }
    let mut md = markdown(&report, &order);
    md.push_str("\n**Figure 2: predicted paths vs ground truth**\n\n");
    for (tag, title, i) in figure_clips(&samples) {
        let preds: Vec<(String, Vec<pidrive_core::geometry::Pose2>, f64)> = rows
            .iter()
            .filter(|(n, _)| n != "ground_truth" && !n.contains('('))
            .map(|(n, r)| (n.clone(), r[i].trajectory.clone(), r[i].ade))
            .collect();
        let file = format!("figure2_{tag}.png");
        pidrive_viz::plot_paths(
            &samples[i],
            &format!("{title}: {}", samples[i].clip_id),
            &preds,
            &args.out.join(&file),
        )?;
        md.push_str(&format!("![{title}]({file})\n"));
    }
    std::fs::write(args.out.join("REPORT.md"), &md)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_noise_scale_must_be_finite_and_not_negative() {
        assert_eq!(super::noise_scale(0.0).unwrap(), 0.0);
        assert_eq!(super::noise_scale(0.5).unwrap(), 0.5);
        for bad in [-0.1, f32::NAN, f32::INFINITY] {
            let err = super::noise_scale(bad).unwrap_err().to_string();
            assert!(err.contains("--noise-scale must be a finite number ≥ 0"), "{err}");
        }
    }
}
