//! A trained policy for inference, shared by evaluation, post-training and the server: the
//! model, its normalisation stats, and how a `Sample` becomes model inputs.

use crate::config::Pi05Config;
use crate::pi05::{Observation, Pi05};
use crate::prompt::{BuiltinVocab, Tokenizer, prompt_text};
use anyhow::Context;
use burn::prelude::*;
pub use pidrive_core::image::resize_rgb;
use pidrive_core::norm::{ChannelStats, NormError, NormStats};
use pidrive_core::sample::Sample;
use pidrive_core::scene::{Command, EgoState};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Normalisation of the model's inputs and outputs, saved as `norm_stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelNorm {
    /// Ego state channels (`EgoState::FIELDS`).
    pub state: NormStats,
    /// Action channels: acceleration, curvature.
    pub actions: NormStats,
    /// How many leading `EgoState::FIELDS` channels the prompt holds: 4 (every one, π0.5's
    /// state) or 1 (the speed alone). The measured acceleration, curvature and yaw rate are the
    /// expert's own current action, so a policy that reads them can imitate by extrapolating its
    /// own motion and ignore the camera — the copycat shortcut of behavior cloning (DESIGN.md
    /// §4). Written only when it is not 4, so older `norm_stats.json` files read and hash as
    /// they did.
    #[serde(default = "all_state_channels", skip_serializing_if = "is_all_state_channels")]
    pub prompt_state_channels: usize,
}

/// Every `EgoState::FIELDS` channel: π0.5's whole state, the default of `prompt_state_channels`.
pub fn all_state_channels() -> usize {
    EgoState::FIELDS.len()
}

fn is_all_state_channels(n: &usize) -> bool {
    *n == EgoState::FIELDS.len()
}

impl ModelNorm {
    pub fn fit(samples: &[Sample]) -> Result<Self, NormError> {
        let states: Vec<Vec<f64>> = samples.iter().map(|s| s.ego_state.to_array().to_vec()).collect();
        let actions: Vec<Vec<f64>> = samples.iter().flat_map(|s| s.actions.iter().map(|a| a.to_vec())).collect();
        Ok(Self {
            state: NormStats::fit(&EgoState::FIELDS, &states)?,
            actions: NormStats::fit(&["accel_mps2", "curvature_per_m"], &actions)?,
            prompt_state_channels: all_state_channels(),
        })
    }

    /// Stand-in stats for a checkpoint that was never trained (`pidrive model init`, random-weight
    /// benchmarks and server tests): Alpamayo's released action stats (accel μ 0.0290 σ 0.6810,
    /// curvature μ 0.000269 σ 0.02615, DESIGN.md §1) and plausible urban ranges for the state.
    pub fn nominal() -> Self {
        let ch = |name: &str, mean: f64, std: f64, q01: f64, q99: f64| ChannelStats {
            name: name.into(),
            mean,
            std,
            q01,
            q99,
            min: q01,
            max: q99,
            count: 0,
        };
        Self {
            state: NormStats {
                channels: vec![
                    ch(EgoState::FIELDS[0], 9.0, 4.0, 0.0, 18.0),
                    ch(EgoState::FIELDS[1], 0.0, 0.7, -2.5, 2.0),
                    ch(EgoState::FIELDS[2], 0.0, 0.03, -0.15, 0.15),
                    ch(EgoState::FIELDS[3], 0.0, 0.15, -0.5, 0.5),
                ],
            },
            actions: NormStats {
                channels: vec![
                    ch("accel_mps2", 0.0290, 0.6810, -2.5, 2.0),
                    ch("curvature_per_m", 0.000269, 0.02615, -0.15, 0.15),
                ],
            },
            prompt_state_channels: all_state_channels(),
        }
    }

    /// A short id of the stats (the server's metadata carries it).
    pub fn id(&self) -> String {
        let text = serde_json::to_string(self).expect("stats serialise");
        let h = pidrive_core::fnv1a(text.as_bytes());
        format!("{h:016x}")
    }

    /// Actions use the action space's z-score (x − μ)/σ (Alpamayo, DESIGN.md §1), not π0.5's quantile
    /// form: curvature's q01..q99 range is set by junction turns (≈ 0.27 1/m), so a quantile unit
    /// is 3.4× coarser than a σ unit (0.04 1/m) and a small normalised error becomes a large
    /// heading drift once integrated. The state in the prompt keeps openpi's quantile bins.
    pub fn normalise_actions(&self, actions: &[[f64; 2]]) -> Vec<f32> {
        actions.iter().flat_map(|a| self.actions.zscore(a).expect("2 channels")).map(|v| v as f32).collect()
    }

    pub fn unnormalise_actions(&self, flat: &[f32]) -> Vec<[f64; 2]> {
        flat.chunks_exact(2)
            .map(|c| {
                let v = self.actions.un_zscore(&[c[0] as f64, c[1] as f64]).expect("2 channels");
                [v[0], v[1]]
            })
            .collect()
    }
}

pub fn decode_png(bytes: &[u8]) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info()?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf)?;
    buf.truncate(info.buffer_size());
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        other => anyhow::bail!("unsupported PNG colour type {other:?}"),
    };
    Ok((info.width, info.height, rgb))
}

/// A sample's camera frames as the model reads them: t0's and, where the sample holds one, the
/// earlier frame, each decoded and resized to `size × size` RGB8.
pub fn sample_frames(sample: &Sample, size: usize) -> anyhow::Result<(Vec<u8>, Option<Vec<u8>>)> {
    let at_size = |png: &[u8]| -> anyhow::Result<Vec<u8>> {
        let (w, h, rgb) = decode_png(png).with_context(|| sample.clip_id.clone())?;
        Ok(resize_rgb(w, h, &rgb, size))
    };
    let prev = if sample.prev_image_png.is_empty() { None } else { Some(at_size(&sample.prev_image_png)?) };
    Ok((at_size(&sample.image_png)?, prev))
}

/// The π0.5 text of a sample: its command (or `drive`) and its discretised normalised state.
pub fn prompt_for(sample: &Sample, command: Command, norm: &ModelNorm) -> String {
    prompt_for_state(&sample.ego_state, command, norm)
}

/// The π0.5 text of an ego state and a command: the state's first `norm.prompt_state_channels`
/// channels.
pub fn prompt_for_state(state: &EgoState, command: Command, norm: &ModelNorm) -> String {
    prompt_with_channels(state, command, norm, norm.prompt_state_channels)
}

/// The π0.5 text with the state's first `channels` channels (`channels` in 1..=4; state
/// dropout in training writes the speed alone).
pub fn prompt_with_channels(state: &EgoState, command: Command, norm: &ModelNorm, channels: usize) -> String {
    let state = norm.state.quantile_normalise(&state.to_array()).expect("4 channels");
    prompt_text(command.as_str(), &state[..channels.clamp(1, state.len())])
}

/// What the policy sees at t0: the front camera (RGB8, `image_size × image_size`, row-major
/// HWC), the ego state and the navigation command; a two-frame policy (`num_images == 2`) also
/// the same camera `PREV_FRAME_STEPS` records earlier, its image masked out where it is `None`
/// (π0.5's missing camera). A one-frame policy ignores `prev_rgb`.
#[derive(Clone, Copy, Debug)]
pub struct PolicyInput<'a> {
    pub rgb: &'a [u8],
    pub prev_rgb: Option<&'a [u8]>,
    pub state: EgoState,
    pub command: Command,
}

/// The model's image inputs, `frames` per row (t0's frame, then the earlier one), each
/// `[B, 3, S, S]` in [−1, 1], with π0.5's per-image masks; an absent earlier frame is black and
/// masked. Evaluation, the closed loop and the server build them here (`observation`); the
/// trainers' batches hold their frames as floats already (`HostBatch::observation`).
pub fn frame_tensors(
    rows: &[(&[u8], Option<&[u8]>)],
    frames: usize,
    s: usize,
    device: &Device,
) -> anyhow::Result<(Vec<Tensor<4>>, Vec<Vec<bool>>)> {
    anyhow::ensure!((1..=2).contains(&frames), "a policy reads 1 or 2 camera frames, not {frames}");
    let b = rows.len();
    let (mut tensors, mut masks) = (Vec::new(), Vec::new());
    for f in 0..frames {
        let mut images = Vec::with_capacity(b * 3 * s * s);
        let mut mask = Vec::with_capacity(b);
        for &(now, prev) in rows {
            let rgb = if f == 0 { Some(now) } else { prev };
            match rgb {
                Some(rgb) => {
                    anyhow::ensure!(rgb.len() == s * s * 3, "image is not {s}×{s} RGB ({} bytes)", rgb.len());
                    push_chw(rgb, &mut images);
                }
                None => images.extend(std::iter::repeat_n(-1.0, 3 * s * s)),
            }
            mask.push(rgb.is_some());
        }
        tensors.push(Tensor::<4>::from_data(TensorData::new(images, [b, 3, s, s]), device));
        masks.push(mask);
    }
    Ok((tensors, masks))
}

/// Appends an RGB8 image (`H·W·3`, row-major) to `out` as the model reads it: channel-major,
/// in [−1, 1]. Every place that feeds images to the model (evaluation, the server, training,
/// vision pre-training) goes through here.
pub fn push_chw(rgb: &[u8], out: &mut Vec<f32>) {
    let n = rgb.len() / 3;
    for c in 0..3 {
        out.extend((0..n).map(|px| rgb[px * 3 + c] as f32 / 255.0 * 2.0 - 1.0));
    }
}

/// Model inputs for a batch: images to `[B, 3, S, S]` in [−1, 1], the prompt (command and
/// binned state) through the built-in vocabulary. Evaluation and the server both build their
/// observations here.
pub fn observation(
    inputs: &[PolicyInput],
    model: &Pi05,
    norm: &ModelNorm,
    device: &Device,
) -> anyhow::Result<Observation> {
    let s = model.cfg.vision.image_size;
    let tokenizer = BuiltinVocab::new();
    let rows: Vec<_> = inputs.iter().map(|i| (i.rgb, i.prev_rgb)).collect();
    let (images, image_masks) = frame_tensors(&rows, model.cfg.num_images, s, device)?;
    let (mut tokens, mut mask) = (Vec::new(), Vec::new());
    for input in inputs {
        let t = tokenizer.encode_padded(&prompt_for_state(&input.state, input.command, norm), model.cfg.max_tokens)?;
        tokens.push(t.ids);
        mask.push(t.mask);
    }
    Ok(Observation { images, image_masks, tokens, token_mask: mask })
}

/// A checkpoint directory from a path that is either one, or a run (then `best/`, else the
/// checkpoint `latest` points at).
pub fn resolve(path: &Path) -> anyhow::Result<PathBuf> {
    if path.join("model.safetensors").exists() {
        return Ok(path.to_path_buf());
    }
    if path.join("best/model.safetensors").exists() {
        return Ok(path.join("best"));
    }
    let pointer = path.join("latest");
    if pointer.exists() {
        let dir = path.join(std::fs::read_to_string(&pointer)?.trim());
        if dir.join("model.safetensors").exists() {
            return Ok(dir);
        }
    }
    anyhow::bail!("{} holds no checkpoint (no model.safetensors, best/ or latest)", path.display())
}

/// A trained policy for inference: the model, its normalisation stats, where it came from, and
/// how it samples.
pub struct Policy {
    pub model: Pi05,
    pub norm: ModelNorm,
    pub dir: PathBuf,
    /// The sampling temperature: the flow integrates from `noise_scale · ε`, ε ~ N(0, I). 1 (the
    /// default) draws from the model's own distribution, as π0.5 does; 0 integrates the learned
    /// ODE from the prior's mean, one deterministic chunk per observation; in between narrows
    /// the draws (Glow's reduced-temperature sampling). Evaluation, closed-loop driving and the
    /// server choose it; training and RL rollouts always sample at 1.
    pub noise_scale: f32,
}

impl Policy {
    /// A policy that samples at temperature 1.
    pub fn new(model: Pi05, norm: ModelNorm, dir: PathBuf) -> Self {
        Self { model, norm, dir, noise_scale: 1.0 }
    }

    /// One `[a m/s², κ 1/m]` chunk per observation: the sampler from `noise_scale · noise`
    /// (`noise`: standard normals, `[B·H·D]` row-major), un-normalised to physical units.
    pub fn sample(&self, obs: &Observation, noise: Vec<f32>, device: &Device) -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
        let cfg = &self.model.cfg;
        let (h, d) = (cfg.action_horizon, cfg.action_dim);
        let b = noise.len() / (h * d);
        anyhow::ensure!(b * h * d == noise.len(), "noise of {} values is not B × {h} × {d}", noise.len());
        let scaled: Vec<f32> = noise.into_iter().map(|x| x * self.noise_scale).collect();
        let noise = Tensor::<3>::from_data(TensorData::new(scaled, [b, h, d]), device);
        let actions: Vec<f32> = self.model.sample_actions(obs, noise, cfg.num_steps).try_into_vec_as()?;
        Ok(actions.chunks(h * d).map(|row| self.norm.unnormalise_actions(row)).collect())
    }
}

/// Writes the three files `load_policy` reads (weights in the LeRobot layout, config, stats).
pub fn save_policy(dir: &Path, model: &Pi05, norm: &ModelNorm) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    model.export().save(&dir.join("model.safetensors"))?;
    std::fs::write(dir.join("model_config.json"), serde_json::to_string_pretty(&model.cfg)?)?;
    std::fs::write(dir.join("norm_stats.json"), serde_json::to_string_pretty(norm)?)?;
    Ok(())
}

/// Loads `model.safetensors` (LeRobot layout), `model_config.json` and `norm_stats.json`.
pub fn load_policy(path: &Path, device: &Device) -> anyhow::Result<Policy> {
    let dir = resolve(path)?;
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).with_context(|| format!("{}/{f}", dir.display()));
    let cfg: Pi05Config = serde_json::from_str(&read("model_config.json")?)?;
    let norm: ModelNorm = serde_json::from_str(&read("norm_stats.json")?)?;
    let model = Pi05::new(&cfg, &Pi05::checkpoint_file(&dir.join("model.safetensors"), device)?)?;
    Ok(Policy::new(model, norm, dir))
}
