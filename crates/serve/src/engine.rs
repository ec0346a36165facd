//! What the inference worker runs: an `Engine` turns a batch of validated requests into physical
//! action chunks. `PolicyEngine` is the π0.5 policy on burn; tests plug in fakes.

use crate::protocol::{InferRequest, ModelInfo};
#[cfg(feature = "engine")]
use burn::prelude::*;
#[cfg(feature = "engine")]
use pidrive_model::policy::{self, Policy, PolicyInput};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A batched policy. Called from one thread only (the inference worker), so it may own state.
pub trait Engine: Send + 'static {
    fn info(&self) -> ModelInfo;
    /// One chunk of `[accel m/s², curvature 1/m]` per request, in order; `seeds[i]` seeds
    /// request `i`'s noise.
    fn infer(&mut self, batch: &[&InferRequest], seeds: &[u64]) -> anyhow::Result<Vec<Vec<[f64; 2]>>>;
}

/// The flow-matching noise of one request: `len` standard normals from ChaCha8 seeded with
/// `seed`, so a request's draw does not depend on what it was batched with.
pub fn request_noise(seed: u64, len: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// The π0.5 policy: `sample_actions` over the batch, then un-normalised to physical units.
#[cfg(feature = "engine")]
pub struct PolicyEngine {
    pub policy: Policy,
    pub device: Device,
    /// `None` when the weights are random (`--random-init`).
    pub checkpoint: Option<String>,
}

#[cfg(feature = "engine")]
impl Engine for PolicyEngine {
    fn info(&self) -> ModelInfo {
        let cfg = &self.policy.model.cfg;
        ModelInfo {
            preset: cfg.preset_name().unwrap_or("custom").to_string(),
            image_size: cfg.vision.image_size,
            num_images: cfg.num_images,
            action_horizon: cfg.action_horizon,
            action_dim: cfg.action_dim,
            num_steps: cfg.num_steps,
            noise_scale: self.policy.noise_scale,
            parameters: cfg.param_counts().total(),
            norm_stats_id: self.policy.norm.id(),
            checkpoint: self.checkpoint.clone(),
        }
    }

    fn infer(&mut self, batch: &[&InferRequest], seeds: &[u64]) -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
        let model = &self.policy.model;
        let (h, d) = (model.cfg.action_horizon, model.cfg.action_dim);
        let inputs: Vec<PolicyInput> = batch
            .iter()
            .map(|r| PolicyInput { rgb: &r.rgb, prev_rgb: r.prev_rgb.as_deref(), state: r.state, command: r.command })
            .collect();
        let obs = policy::observation(&inputs, model, &self.policy.norm, &self.device)?;
        let noise: Vec<f32> = seeds.iter().flat_map(|&s| request_noise(s, h * d)).collect();
        self.policy.sample(&obs, noise, &self.device)
    }
}
