//! Open-loop evaluation (paper §4–5, DESIGN.md §6): one sampled rollout per model and clip at a fixed
//! seed, beside the baselines (constant velocity, constant velocity + curvature, the ground truth
//! itself), scored by `core`'s metrics and reward so every table agrees with the RL reward.
//!
//! Conventions: ADE/FDE on XY over the 64 poses; L2 at 1/2/3 s is the distance at that pose;
//! jerk ratios are per clip (model / human, finite-difference longitudinal jerk), then mean and
//! median over clips with a defined ratio; `turn_command_accuracy` is the fraction of clips
//! commanded `turn left`/`turn right` whose predicted meta-action is that turn.

pub mod closed_loop;
pub mod stats;

use anyhow::Result;
use burn::prelude::*;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{DT_S, action_to_traj};
use pidrive_core::metrics::{ade, fde, jerk_ratio, l2_at, mean_median};
use pidrive_core::reward::{RewardConfig, score};
use pidrive_core::sample::Sample;
use pidrive_core::scene::Command;
use pidrive_model::policy::{self, ModelNorm, Policy, PolicyInput};
use pidrive_model::{Observation, Pi05};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

/// A clip with its image at the model's resolution (RGB8).
pub struct EvalClip {
    pub sample: Sample,
    pub rgb: Vec<u8>,
    /// The earlier frame at the model's size, where the clip holds one (`Sample::prev_image_png`).
    pub prev_rgb: Option<Vec<u8>>,
}

/// How a model's inputs are altered for an ablation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Ablation {
    pub blank_camera: bool,
    pub drop_commands: bool,
}

/// What predicts a trajectory.
pub enum Predictor<'a> {
    Policy { policy: &'a Policy, ablation: Ablation },
    ConstantVelocity,
    ConstantCurvature,
    GroundTruth,
}

/// Per-clip results of one model.
#[derive(Clone, Debug, Serialize)]
pub struct ClipResult {
    pub clip_id: String,
    pub scenario: String,
    pub command: String,
    pub is_night: bool,
    pub ade: f64,
    pub fde: f64,
    pub l2_1s: f64,
    pub l2_2s: f64,
    pub l2_3s: f64,
    pub jerk_rms_ratio: Option<f64>,
    pub jerk_peak_ratio: Option<f64>,
    pub dac: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub progress: f64,
    pub cmd: f64,
    pub reward: f64,
    pub collision: bool,
    pub meta_action: String,
    #[serde(skip)]
    pub trajectory: Vec<Pose2>,
}

/// The noise of clip `index` for sample `k`: a function of (seed, index, k) only, so every model
/// sees the same draw whatever the batching.
pub fn clip_noise(seed: u64, index: usize, k: usize, len: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(
        seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03),
    );
    (0..len).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// Model inputs for a batch of clips (`model::policy::observation`, with the ablations applied).
pub fn observation(
    clips: &[&EvalClip],
    model: &Pi05,
    norm: &ModelNorm,
    ablation: Ablation,
    device: &Device,
) -> Result<Observation> {
    let s = model.cfg.vision.image_size;
    let blank = vec![0u8; s * s * 3]; // 0 → −1.0 exactly, as a blanked camera always was
    let mut inputs = Vec::with_capacity(clips.len());
    for c in clips {
        anyhow::ensure!(c.rgb.len() == s * s * 3, "{}: image is not {s}×{s}", c.sample.clip_id);
        let prev = c.prev_rgb.as_deref().map(|p| if ablation.blank_camera { &blank[..] } else { p });
        inputs.push(PolicyInput {
            rgb: if ablation.blank_camera { &blank } else { &c.rgb },
            prev_rgb: prev,
            state: c.sample.ego_state,
            command: if ablation.drop_commands { Command::Drive } else { c.sample.command },
        });
    }
    policy::observation(&inputs, model, norm, device)
}

/// Per clip, per draw: a chunk of `[a, κ]` in physical units.
pub type Chunks = Vec<Vec<Vec<[f64; 2]>>>;

/// Samples `k` action chunks (physical units) per clip from a policy, with per-clip seeded noise.
/// Returns the chunks and the mean model time per clip and sample (ms).
pub fn sample_policy(
    policy: &Policy,
    clips: &[EvalClip],
    ablation: Ablation,
    seed: u64,
    k: usize,
    batch: usize,
    device: &Device,
) -> Result<(Chunks, f64)> {
    let cfg = &policy.model.cfg;
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let mut out: Chunks = (0..clips.len()).map(|_| Vec::new()).collect();
    let mut model_s = 0.0;
    for sample_k in 0..k {
        for start in (0..clips.len()).step_by(batch.max(1)) {
            let chunk: Vec<&EvalClip> = clips[start..(start + batch).min(clips.len())].iter().collect();
            let obs = observation(&chunk, &policy.model, &policy.norm, ablation, device)?;
            let noise: Vec<f32> = (0..chunk.len()).flat_map(|i| clip_noise(seed, start + i, sample_k, h * d)).collect();
            let t = Instant::now();
            let actions = policy.sample(&obs, noise, device)?;
            model_s += t.elapsed().as_secs_f64();
            for (i, chunk) in actions.into_iter().enumerate() {
                out[start + i].push(chunk);
            }
        }
    }
    Ok((out, model_s * 1e3 / (clips.len() * k).max(1) as f64))
}

fn score_clip(sample: &Sample, traj: Vec<Pose2>, reward: &RewardConfig) -> Result<ClipResult> {
    let gt = &sample.future;
    let r = score(&traj, &sample.scene, sample.command, gt, reward)?;
    let jr = jerk_ratio(&traj, gt);
    Ok(ClipResult {
        clip_id: sample.clip_id.clone(),
        scenario: sample.scenario.clone(),
        command: sample.command.as_str().into(),
        is_night: sample.is_night,
        ade: ade(&traj, gt),
        fde: fde(&traj, gt),
        l2_1s: l2_at(&traj, gt, 1.0),
        l2_2s: l2_at(&traj, gt, 2.0),
        l2_3s: l2_at(&traj, gt, 3.0),
        jerk_rms_ratio: jr.map(|j| j.0),
        jerk_peak_ratio: jr.map(|j| j.1),
        dac: r.dac,
        ttc: r.ttc,
        comfort: r.comfort,
        progress: r.progress,
        cmd: r.r_cmd,
        reward: r.total,
        collision: r.collision,
        meta_action: r.meta_action.as_str().into(),
        trajectory: traj,
    })
}

/// Aggregates of one model (the `report.json` entry).
#[derive(Clone, Debug, Serialize)]
pub struct ModelSummary {
    pub ade_mean: f64,
    pub ade_median: f64,
    pub fde_mean: f64,
    pub fde_median: f64,
    pub l2_1s_mean: f64,
    pub l2_2s_mean: f64,
    pub l2_3s_mean: f64,
    pub jerk_rms_ratio_mean: f64,
    pub jerk_rms_ratio_median: f64,
    pub jerk_peak_ratio_mean: f64,
    pub jerk_peak_ratio_median: f64,
    /// Clips with a defined jerk ratio (human jerk above the floor).
    pub jerk_ratio_clips: usize,
    pub turn_command_accuracy: f64,
    pub turn_clips: usize,
    pub dac: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub progress: f64,
    pub command_match: f64,
    pub reward: f64,
    pub collision_rate: f64,
    /// Mean model time per clip (ms), and the rate it allows.
    pub infer_ms: f64,
    pub infer_hz: f64,
    /// minADE over `samples` draws, when more than one was asked for.
    pub min_ade_mean: Option<f64>,
}

pub fn summarise(results: &[ClipResult], infer_ms: f64, min_ade: Option<&[f64]>) -> ModelSummary {
    let col = |f: fn(&ClipResult) -> f64| -> Vec<f64> { results.iter().map(f).collect() };
    let mm = |v: Vec<f64>| mean_median(&v).unwrap_or((f64::NAN, f64::NAN));
    let mean = |v: Vec<f64>| mm(v).0;
    let rms: Vec<f64> = results.iter().filter_map(|r| r.jerk_rms_ratio).collect();
    let peak: Vec<f64> = results.iter().filter_map(|r| r.jerk_peak_ratio).collect();
    let turns: Vec<&ClipResult> =
        results.iter().filter(|r| r.command == "turn left" || r.command == "turn right").collect();
    let (ade_mean, ade_median) = mm(col(|r| r.ade));
    let (fde_mean, fde_median) = mm(col(|r| r.fde));
    let (jr_mean, jr_median) = mm(rms.clone());
    let (jp_mean, jp_median) = mm(peak);
    ModelSummary {
        ade_mean,
        ade_median,
        fde_mean,
        fde_median,
        l2_1s_mean: mean(col(|r| r.l2_1s)),
        l2_2s_mean: mean(col(|r| r.l2_2s)),
        l2_3s_mean: mean(col(|r| r.l2_3s)),
        jerk_rms_ratio_mean: jr_mean,
        jerk_rms_ratio_median: jr_median,
        jerk_peak_ratio_mean: jp_mean,
        jerk_peak_ratio_median: jp_median,
        jerk_ratio_clips: rms.len(),
        turn_command_accuracy: if turns.is_empty() {
            f64::NAN
        } else {
            turns.iter().filter(|r| r.meta_action == r.command).count() as f64 / turns.len() as f64
        },
        turn_clips: turns.len(),
        dac: mean(col(|r| r.dac)),
        ttc: mean(col(|r| r.ttc)),
        comfort: mean(col(|r| r.comfort)),
        progress: mean(col(|r| r.progress)),
        command_match: mean(col(|r| r.cmd)),
        reward: mean(col(|r| r.reward)),
        collision_rate: mean(col(|r| r.collision as u8 as f64)),
        infer_ms,
        infer_hz: if infer_ms > 0.0 { 1e3 / infer_ms } else { f64::INFINITY },
        min_ade_mean: min_ade.map(|m| mean_median(m).map_or(f64::NAN, |x| x.0)),
    }
}

/// Evaluates one predictor on every clip.
pub fn evaluate(
    predictor: &Predictor,
    clips: &[EvalClip],
    seed: u64,
    samples: usize,
    batch: usize,
    device: &Device,
) -> Result<(Vec<ClipResult>, ModelSummary)> {
    let reward = RewardConfig::default();
    let mut results = Vec::with_capacity(clips.len());
    let mut min_ades = Vec::new();
    let mut infer_ms = 0.0;
    match predictor {
        Predictor::Policy { policy, ablation } => {
            let (chunks, ms) = sample_policy(policy, clips, *ablation, seed, samples.max(1), batch, device)?;
            infer_ms = ms;
            for (clip, draws) in clips.iter().zip(chunks) {
                let trajs: Vec<Vec<Pose2>> =
                    draws.iter().map(|a| action_to_traj(a, clip.sample.v0_mps, DT_S)).collect();
                if samples > 1 {
                    min_ades.push(pidrive_core::metrics::min_ade(&trajs, &clip.sample.future));
                }
                results.push(score_clip(&clip.sample, trajs[0].clone(), &reward)?);
            }
        }
        other => {
            for clip in clips {
                let s = &clip.sample;
                let t = Instant::now();
                let traj = match other {
                    Predictor::ConstantVelocity => action_to_traj(&vec![[0.0, 0.0]; s.future.len()], s.v0_mps, DT_S),
                    Predictor::ConstantCurvature => {
                        action_to_traj(&vec![[0.0, s.ego_state.curvature_per_m]; s.future.len()], s.v0_mps, DT_S)
                    }
                    _ => s.future.clone(),
                };
                infer_ms += t.elapsed().as_secs_f64() * 1e3 / clips.len() as f64;
                results.push(score_clip(s, traj, &reward)?);
            }
        }
    }
    let summary = summarise(&results, infer_ms, (samples > 1 && !min_ades.is_empty()).then_some(&min_ades[..]));
    Ok((results, summary))
}

/// The evaluation's JSON report (the contract of `report.json`).
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub n_clips: usize,
    pub seed: u64,
    pub split: String,
    pub samples: usize,
    /// The policies' sampling temperature (`Policy::noise_scale`; 1 = their own distribution).
    pub noise_scale: f32,
    pub models: BTreeMap<String, ModelSummary>,
}

fn f(x: f64) -> String {
    if x.is_nan() { "–".into() } else { format!("{x:.2}") }
}

/// Table 1, Table 2 and the sub-scores as Markdown.
pub fn markdown(report: &Report, order: &[String]) -> String {
    let temperature = if report.noise_scale == 1.0 {
        String::new()
    } else if report.noise_scale == 0.0 {
        " at noise scale 0 (the ODE from the prior's mean: deterministic)".into()
    } else {
        format!(" at noise scale {}", report.noise_scale)
    };
    let mut s = format!(
        "Open-loop evaluation on {} `{}` clips, one sampled rollout per model and clip{temperature}, seed {}.\n\n",
        report.n_clips, report.split, report.seed
    );
    s.push_str("**Table 1: displacement error (m)**\n\n| model | m.ADE | md.ADE | m.FDE | md.FDE | L2@1s | L2@2s | L2@3s |\n|---|---:|---:|---:|---:|---:|---:|---:|\n");
    for name in order {
        let m = &report.models[name];
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} |\n",
            f(m.ade_mean),
            f(m.ade_median),
            f(m.fde_mean),
            f(m.fde_median),
            f(m.l2_1s_mean),
            f(m.l2_2s_mean),
            f(m.l2_3s_mean)
        ));
    }
    s.push_str("\n**Table 2: longitudinal jerk, model / human (1.0 = human-like)**\n\n| model | RMS mean | RMS median | peak mean | peak median |\n|---|---:|---:|---:|---:|\n");
    for name in order {
        let m = &report.models[name];
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} |\n",
            f(m.jerk_rms_ratio_mean),
            f(m.jerk_rms_ratio_median),
            f(m.jerk_peak_ratio_mean),
            f(m.jerk_peak_ratio_median)
        ));
    }
    s.push_str("\n**Driving sub-scores (mean over clips) and latency**\n\n| model | DAC | TTC | comfort | progress | command match | reward | collisions | turn accuracy | infer ms | Hz |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for name in order {
        let m = &report.models[name];
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {:.1}% | {} | {} | {} |\n",
            f(m.dac),
            f(m.ttc),
            f(m.comfort),
            f(m.progress),
            f(m.command_match),
            f(m.reward),
            100.0 * m.collision_rate,
            if m.turn_command_accuracy.is_nan() {
                "–".into()
            } else {
                format!("{:.1}%", 100.0 * m.turn_command_accuracy)
            },
            f(m.infer_ms),
            if m.infer_hz.is_finite() { f(m.infer_hz) } else { "–".into() }
        ));
    }
    s
}

/// Per-clip CSV of all models.
pub fn csv(rows: &[(String, Vec<ClipResult>)]) -> String {
    let mut s = String::from(
        "model,clip_id,scenario,command,is_night,ade,fde,l2_1s,l2_2s,l2_3s,jerk_rms_ratio,jerk_peak_ratio,dac,ttc,comfort,progress,cmd,reward,collision,meta_action\n",
    );
    for (name, results) in rows {
        for r in results {
            let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.5}"));
            s.push_str(&format!(
                "{name},{},{},{},{},{:.5},{:.5},{:.5},{:.5},{:.5},{},{},{:.4},{:.4},{:.4},{:.4},{},{:.5},{},{}\n",
                r.clip_id,
                r.scenario,
                r.command,
                r.is_night,
                r.ade,
                r.fde,
                r.l2_1s,
                r.l2_2s,
                r.l2_3s,
                o(r.jerk_rms_ratio),
                o(r.jerk_peak_ratio),
                r.dac,
                r.ttc,
                r.comfort,
                r.progress,
                r.cmd,
                r.reward,
                r.collision,
                r.meta_action
            ));
        }
    }
    s
}

/// The machine a result was measured on: the CPU model (`/proc/cpuinfo`), its core count, the
/// host kernels' vector ISA and whether the CPU has AVX-512 (the gemm crate's choice). Results
/// name it because float rounding differs between ISAs and training trajectories diverge.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    #[cfg(target_arch = "x86_64")]
    let avx512 = std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    let avx512 = false;
    format!(
        "{cpu}, {cores} cores; kernels {}, AVX-512 {}",
        pidrive_model::kernels::vector_isa(),
        if avx512 { "yes" } else { "no" }
    )
}
