//! The parity contract with LeRobot's `PI05Pytorch` (`pidrive model parity`): a config JSON, a
//! state dict, inputs in LeRobot's argument names; outputs the per-element training loss for the
//! given noise and time, and the sampler's actions from that noise.
//!
//! Inputs (`I.safetensors`): `image0..imageN-1` `[B,3,H,W]` f32 in [−1, 1], `img_mask0..` `[B]`
//! u8, `tokens` `[B,L]` i64, `lang_mask` `[B,L]` u8, `actions`, `noise` `[B,H,D]` f32, `time` `[B]`
//! f32 (openpi convention, t = 1 is noise). Outputs: `loss` `[B,H,D]`, `sampled_actions` `[B,H,D]`.

use crate::config::Pi05Config;
use crate::pi05::{Observation, Pi05};
use crate::weights::{Export, WeightsError, read_safetensors};
use burn::prelude::*;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum ParityError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("config {path}: {message}")]
    Config { path: String, message: String },
    #[error("inputs: {0}")]
    Inputs(String),
}

type Map = crate::weights::TensorMap;

fn get<'a>(map: &'a Map, key: &str) -> Result<&'a (Vec<usize>, Vec<f32>), ParityError> {
    map.get(key).ok_or_else(|| ParityError::Inputs(format!("missing tensor {key:?}")))
}

pub fn load_config(path: &Path) -> Result<Pi05Config, ParityError> {
    let err = |m: String| ParityError::Config { path: path.display().to_string(), message: m };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let cfg: Pi05Config = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
    cfg.validate().map_err(|e| err(e.to_string()))?;
    Ok(cfg)
}

/// The observation, actions, noise and time of an inputs file.
pub fn load_inputs(map: &Map, device: &Device) -> Result<(Observation, Tensor<3>, Tensor<3>, Vec<f32>), ParityError> {
    let (tok_shape, tok) = get(map, "tokens")?;
    let (b, l) = (tok_shape[0], tok_shape[1]);
    let (_, lang) = get(map, "lang_mask")?;
    let mut images = Vec::new();
    let mut image_masks = Vec::new();
    for i in 0.. {
        let Some((shape, values)) = map.get(&format!("image{i}")) else { break };
        images.push(Tensor::<4>::from_data(
            TensorData::new(values.clone(), [shape[0], shape[1], shape[2], shape[3]]),
            device,
        ));
        let (_, m) = get(map, &format!("img_mask{i}"))?;
        image_masks.push(m.iter().map(|v| *v != 0.0).collect());
    }
    let obs = Observation {
        images,
        image_masks,
        tokens: (0..b).map(|r| tok[r * l..(r + 1) * l].iter().map(|v| *v as u32).collect()).collect(),
        token_mask: (0..b).map(|r| lang[r * l..(r + 1) * l].iter().map(|v| *v != 0.0).collect()).collect(),
    };
    let t3 = |key: &str| -> Result<Tensor<3>, ParityError> {
        let (s, v) = get(map, key)?;
        Ok(Tensor::<3>::from_data(TensorData::new(v.clone(), [s[0], s[1], s[2]]), device))
    };
    let (_, time) = get(map, "time")?;
    Ok((obs, t3("actions")?, t3("noise")?, time.clone()))
}

/// Runs the contract and returns `(loss, sampled_actions)` as tensors.
pub fn run(
    config: &Path,
    weights: &Path,
    inputs: &Path,
    device: &Device,
) -> Result<(Tensor<3>, Tensor<3>), ParityError> {
    let cfg = load_config(config)?;
    let model = Pi05::new(&cfg, &Pi05::checkpoint_file(weights, device)?)?;
    let map = read_safetensors(inputs)?;
    let (obs, actions, noise, time) = load_inputs(&map, device)?;
    let loss = model.compute_loss(&obs, actions, noise.clone(), &time);
    let sampled = model.sample_actions(&obs, noise, cfg.num_steps);
    Ok((loss, sampled))
}

/// Writes a run's `loss` and `sampled_actions` to `out` (safetensors).
pub fn save_outputs(out: &Path, loss: &Tensor<3>, sampled: &Tensor<3>) -> Result<(), ParityError> {
    let mut e = Export::default();
    e.put("loss".into(), loss);
    e.put("sampled_actions".into(), sampled);
    Ok(e.save(out)?)
}

/// The device check's inputs (`pidrive model device-check`): batch 2, every image random
/// in [−1, 1] but the second row's last camera masked, 24 tokens with the last 5 of row 1 padding,
/// normal actions and noise, times in [0.05, 0.95]; all drawn on the host from ChaCha8(`seed`),
/// so every device sees the same numbers.
pub fn seeded_inputs(cfg: &Pi05Config, seed: u64, device: &Device) -> (Observation, Tensor<3>, Tensor<3>, Vec<f32>) {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_c0de);
    let (b, l, s) = (2usize, 24usize.min(cfg.max_tokens), cfg.vision.image_size);
    let images = (0..cfg.num_images)
        .map(|_| {
            let v: Vec<f32> = (0..b * 3 * s * s).map(|_| rng.random_range(-1.0..1.0)).collect();
            Tensor::<4>::from_data(TensorData::new(v, [b, 3, s, s]), device)
        })
        .collect();
    let last = cfg.num_images - 1;
    let image_masks = (0..cfg.num_images).map(|i| vec![true, i != last || cfg.num_images == 1]).collect();
    let tokens = (0..b).map(|_| (0..l).map(|_| rng.random_range(0..cfg.vocab_size as u32)).collect()).collect();
    let token_mask = (0..b).map(|r| (0..l).map(|k| r == 0 || k + 5 < l).collect()).collect();
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let mut normal = |n: usize| -> Vec<f32> { (0..n).map(|_| StandardNormal.sample(&mut rng)).collect() };
    let actions = Tensor::<3>::from_data(TensorData::new(normal(b * h * d), [b, h, d]), device);
    let noise = Tensor::<3>::from_data(TensorData::new(normal(b * h * d), [b, h, d]), device);
    let time = (0..b).map(|_| rng.random_range(0.05..0.95)).collect();
    (Observation { images, image_masks, tokens, token_mask }, actions, noise, time)
}

/// The device check: a `preset` model with every weight random from ChaCha8(`seed`) on the host,
/// run on `device` over `seeded_inputs`; returns `(loss, sampled_actions)`.
pub fn run_seeded(cfg: &Pi05Config, seed: u64, device: &Device) -> Result<(Tensor<3>, Tensor<3>), ParityError> {
    let model = Pi05::new(cfg, &crate::Weights::random_all(seed, device))?;
    let (obs, actions, noise, time) = seeded_inputs(cfg, seed, device);
    let loss = model.compute_loss(&obs, actions, noise.clone(), &time);
    let sampled = model.sample_actions(&obs, noise, cfg.num_steps);
    Ok((loss, sampled))
}

/// Largest |a − b| / (|b| + 1e-6·max|b| ) style relative error: max|a − b| / max|b|.
pub fn max_relative_error(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}
