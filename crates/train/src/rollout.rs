//! What GRPO and DPO share: candidate chunks sampled from a policy for a batch of scenes, scored
//! by the core's reward, and the flow-loss surrogate `L_FM(a, o)` of given candidates on fixed
//! (t, ε) draws, computed with one backbone pass per scene.
//!
//! Exploration enters in two selectable ways: the initial noise only (the deterministic Euler
//! ODE sampler of π0.5 — candidates differ because their starting noise does), or Flow-GRPO's
//! SDE sampler (Liu et al. 2025, `sde_step_with_logprob`), which adds noise at every Euler step
//! with σ_t = a·√(t / (1 − t)) and the drift correction that keeps the marginals. Either way the
//! log-probability surrogate is the flow loss of the final chunk (FPO style), not the SDE's
//! transition density.

use anyhow::{Context, Result};
use burn::prelude::*;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{DT_S, action_to_traj};
use pidrive_core::reward::{RewardConfig, RewardTerms, score};
use pidrive_core::sample::Sample;
use pidrive_core::scene::Command;
use pidrive_eval::{Ablation, EvalClip, ModelSummary, Predictor, evaluate};
use pidrive_model::policy::{ModelNorm, Policy};
use pidrive_model::{Observation, Pi05};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Beta, Distribution, StandardNormal};

/// How candidates explore.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Exploration {
    /// Initial noise only (π0.5's deterministic Euler sampler).
    Ode,
    /// Flow-GRPO's SDE sampler with noise level `a`.
    Sde { level: f64 },
}

impl Exploration {
    pub fn parse(name: &str, level: f64) -> Result<Self, String> {
        match name {
            "ode" => Ok(Self::Ode),
            "sde" if level >= 0.0 && level.is_finite() => Ok(Self::Sde { level }),
            "sde" => Err(format!("sde_noise_level must be finite and ≥ 0, got {level}")),
            other => Err(format!("exploration {other:?}: expected ode or sde")),
        }
    }
}

/// `group` candidates per observation row, normalised, flattened `[rows·group, H, D]` in row-major
/// order (row 0's candidates first). `noise` holds the initial noise of every candidate.
pub fn sample_group(
    model: &Pi05,
    obs: &Observation,
    group: usize,
    noise: Vec<f32>,
    exploration: Exploration,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    let (h, d) = (model.cfg.action_horizon, model.cfg.action_dim);
    let rows: Vec<usize> = (0..obs.batch_size()).flat_map(|s| std::iter::repeat_n(s, group)).collect();
    let n = rows.len();
    anyhow::ensure!(noise.len() == n * h * d, "noise for {} candidates, expected {n}", noise.len() / (h * d));
    let cache = model.prefix_cache(obs).select(&rows);
    let device = model.device();
    let steps = model.cfg.num_steps;
    let dt = -1.0 / steps as f64;
    let mut x = Tensor::<3>::from_data(TensorData::new(noise, [n, h, d]), &device);
    for i in 0..steps {
        let t = 1.0 + i as f64 * dt;
        let v = model.denoise_step(&cache, x.clone(), &vec![t as f32; n]);
        x = match exploration {
            Exploration::Ode => x + v.mul_scalar(dt),
            Exploration::Sde { level } => {
                // Flow-GRPO: at t = 1 the denominator uses the next time (σ_max substitution).
                let denom = if i == 0 { -dt } else { 1.0 - t };
                let s = level * (t / denom).sqrt();
                let z: Vec<f32> = (0..n * h * d).map(|_| StandardNormal.sample(rng)).collect();
                let z = Tensor::<3>::from_data(TensorData::new(z, [n, h, d]), &device);
                x.mul_scalar(1.0 + s * s / (2.0 * t) * dt)
                    + v.mul_scalar((1.0 + s * s * (1.0 - t) / (2.0 * t)) * dt)
                    + z.mul_scalar(s * (-dt).sqrt())
            }
        };
    }
    Ok(x.try_into_vec_as::<f32>()?)
}

/// A scored candidate.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// Normalised actions, `H·D` (what the surrogate is evaluated on).
    pub normalised: Vec<f32>,
    /// Physical (a, κ).
    pub actions: Vec<[f64; 2]>,
    pub trajectory: Vec<Pose2>,
    pub terms: RewardTerms,
}

/// Integrates and scores the candidates of one scene under `command` (the command the policy was
/// given). A non-finite action is an error naming the clip, never a score.
pub fn score_candidates(
    sample: &Sample,
    command: Command,
    normalised: &[f32],
    norm: &ModelNorm,
    horizon: usize,
    reward: &RewardConfig,
) -> Result<Vec<Candidate>> {
    let per = horizon * 2;
    normalised
        .chunks(per)
        .map(|row| {
            anyhow::ensure!(
                row.iter().all(|v| v.is_finite()),
                "{}: the policy produced a non-finite action chunk",
                sample.clip_id
            );
            let actions = norm.unnormalise_actions(row);
            let trajectory = action_to_traj(&actions, sample.v0_mps, DT_S);
            let terms = score(&trajectory, &sample.scene, command, &sample.future, reward)
                .with_context(|| format!("{}: scoring a candidate", sample.clip_id))?;
            Ok(Candidate { normalised: row.to_vec(), actions, trajectory, terms })
        })
        .collect()
}

/// Group-standardised advantages A = (R − mean)/(std + ε), per consecutive group of `group`
/// rewards (population std, as Flow-GRPO's `(r − mean) / (std + 1e-4)`).
pub fn group_advantages(rewards: &[f64], group: usize, eps: f64) -> Vec<f64> {
    rewards
        .chunks(group)
        .flat_map(|g| {
            let n = g.len() as f64;
            let mean = g.iter().sum::<f64>() / n;
            let std = (g.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
            g.iter().map(move |r| (r - mean) / (std + eps))
        })
        .collect()
}

/// The mean over consecutive groups of `group` rewards of each group's population std: how much
/// a group's candidates (or rollouts) differ, i.e. how much signal the advantages carry.
pub fn mean_group_std(rewards: &[f64], group: usize) -> f64 {
    let groups = rewards.chunks(group);
    let n = groups.len().max(1) as f64;
    groups
        .map(|g| {
            let mu = g.iter().sum::<f64>() / g.len() as f64;
            (g.iter().map(|r| (r - mu).powi(2)).sum::<f64>() / g.len() as f64).sqrt()
        })
        .sum::<f64>()
        / n
}

/// K flow draws (t, ε) per candidate, fixed for a whole update: old, new and reference policy
/// are all evaluated on these. The draws are i.i.d., so a caller may read the `candidates · k`
/// rows in either order: GRPO/DPO read them candidate-major, BC's extra draws
/// (`bc::all_draws`, `candidates` = the batch) draw-major.
#[derive(Clone, Debug)]
pub struct FlowDraws {
    /// Per draw (`candidates · k` rows, in sampling order), `H·D` values.
    pub noise: Vec<f32>,
    pub t: Vec<f32>,
    pub k: usize,
}

impl FlowDraws {
    /// openpi's training time distribution t = Beta(α, β)·0.999 + 0.001.
    pub fn sample(
        candidates: usize,
        k: usize,
        len: usize,
        time_beta: (f64, f64),
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let beta = Beta::new(time_beta.0, time_beta.1).map_err(|e| anyhow::anyhow!("time beta: {e}"))?;
        let noise = (0..candidates * k * len).map(|_| StandardNormal.sample(rng)).collect();
        let t = (0..candidates * k).map(|_| (beta.sample(rng) * 0.999 + 0.001) as f32).collect();
        Ok(Self { noise, t, k })
    }
}

/// The surrogate of a batch of candidates: per-candidate flow loss (mean over its K draws and all
/// elements) `[C]`, and the predicted velocity of every draw `[C·K, H, D]` (for the KL).
pub struct Surrogate {
    pub loss: Tensor<1>,
    pub velocity: Tensor<3>,
}

/// `L_FM(a_c, o_{scene(c)})` on the draws: the backbone runs once per scene and every candidate
/// and draw reuses its keys and values (the same numbers as a full forward per row; the model
/// tests check values and gradients). `normalised` holds `C·H·D` actions, `scene_of` maps a
/// candidate to its observation row.
pub fn surrogate(
    model: &Pi05,
    obs: &Observation,
    scene_of: &[usize],
    normalised: &[f32],
    draws: &FlowDraws,
    channel_weights: Option<&[f32]>,
) -> Surrogate {
    let (h, d) = (model.cfg.action_horizon, model.cfg.action_dim);
    let (c, k) = (scene_of.len(), draws.k);
    let device = model.device();
    let rows: Vec<usize> = scene_of.iter().flat_map(|&s| std::iter::repeat_n(s, k)).collect();
    let actions: Vec<f32> =
        normalised.chunks(h * d).flat_map(|a| std::iter::repeat_n(a, k).flatten().copied()).collect();
    let cache = model.prefix_cache(obs).select(&rows);
    let a = Tensor::<3>::from_data(TensorData::new(actions, [c * k, h, d]), &device);
    let e = Tensor::<3>::from_data(TensorData::new(draws.noise.clone(), [c * k, h, d]), &device);
    let (v, u) = model.flow_on_cache(&cache, a, e, &draws.t);
    let mut sq = (u - v.clone()).square();
    if let Some(w) = channel_weights {
        let w = Tensor::<1>::from_data(TensorData::new(w.to_vec(), [d]), &device).reshape([1, 1, d]);
        sq = sq * w;
    }
    let per_draw = sq.reshape([c, k * h * d]).mean_dim(1).reshape([c]);
    Surrogate { loss: per_draw, velocity: v }
}

/// PPO's clipped surrogate objective as a loss: −mean(min(r·A, clip(r, 1 − ε, 1 + ε)·A)), with
/// r = exp(log_ratio). Returns the loss and the fraction of candidates whose ratio lies outside
/// the trust region.
pub fn clipped_objective(log_ratio: Tensor<1>, advantages: Tensor<1>, eps: f64) -> (Tensor<1>, f64) {
    let r = log_ratio.exp();
    let outside = r.clone().lower_elem(1.0 - eps).float() + r.clone().greater_elem(1.0 + eps).float();
    let clip_frac = outside.mean().into_scalar::<f32>() as f64;
    let unclipped = r.clone() * advantages.clone();
    let clipped = r.clamp(1.0 - eps, 1.0 + eps) * advantages;
    (unclipped.min_pair(clipped).mean().neg(), clip_frac)
}

/// Scores a model on fixed validation clips (one seeded sample each, the same noise per clip at
/// every call): the post-training runs' `eval/*` metrics.
pub fn evaluate_model(
    model: &Pi05,
    norm: &ModelNorm,
    clips: &[EvalClip],
    seed: u64,
    device: &Device,
) -> Result<ModelSummary> {
    let policy = Policy::new(model.valid(), norm.clone(), Default::default());
    let (_, summary) =
        evaluate(&Predictor::Policy { policy: &policy, ablation: Ablation::default() }, clips, seed, 1, 16, device)?;
    Ok(summary)
}

/// The `eval/*` line of `metrics.jsonl`.
pub fn eval_json(step: usize, e: &ModelSummary) -> serde_json::Value {
    serde_json::json!({
        "step": step,
        "eval/reward": e.reward,
        "eval/ade": e.ade_mean,
        "eval/fde": e.fde_mean,
        "eval/jerk_rms_ratio": e.jerk_rms_ratio_median,
        "eval/command_match": e.command_match,
        "eval/collision_rate": e.collision_rate,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Gradients;

    #[test]
    fn advantages_are_zero_mean_unit_std_per_group() {
        let rewards = [0.1, 0.5, 0.3, 0.9, -1.0, 2.0, 0.0, 0.4, 5.0, 5.5, 4.0, 6.0];
        let adv = group_advantages(&rewards, 4, 1e-8);
        for g in adv.chunks(4) {
            let mean = g.iter().sum::<f64>() / 4.0;
            let std = (g.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
            assert!(mean.abs() < 1e-12 && (std - 1.0).abs() < 1e-6, "mean {mean}, std {std}");
        }
        // A group whose rewards are all equal teaches nothing.
        assert!(group_advantages(&[0.7; 8], 8, 1e-4).iter().all(|a| a.abs() < 1e-9));
    }

    #[test]
    fn the_clipped_objective_has_no_gradient_outside_the_trust_region_in_the_advantage_direction() {
        let device = Device::flex().autodiff();
        let eps = 0.2;
        // (log r, A): r above 1 + ε with A > 0, below 1 − ε with A < 0 (clipped: no gradient);
        // the mirror cases and an inside point keep their gradient.
        let cases =
            [(0.5f32, 1.0f32, false), (-0.5, -1.0, false), (0.5, -1.0, true), (-0.5, 1.0, true), (0.05, 1.0, true)];
        for (lr, a, has_grad) in cases {
            let log_ratio = Tensor::<1>::from_data(TensorData::new(vec![lr], [1]), &device).require_grad();
            let adv = Tensor::<1>::from_data(TensorData::new(vec![a], [1]), &device);
            let (loss, frac) = clipped_objective(log_ratio.clone(), adv, eps);
            let grads: Gradients = loss.backward();
            let g = log_ratio.grad(&grads).expect("a gradient").into_scalar::<f32>();
            assert_eq!(g != 0.0, has_grad, "log r {lr}, A {a}: gradient {g}");
            assert_eq!(frac, if lr.abs() > 0.2 { 1.0 } else { 0.0 });
        }
    }
}
