//! The training data pipeline: samples → normalised, tokenized batches.
//!
//! - Images are decoded once (PNG → RGB8), resized to the preset's resolution (bilinear), and
//!   fed in [−1, 1].
//! - Normalisation stats (quantile form, openpi's) of the ego state and of the (a, κ) actions are
//!   computed once from the train split and stored with the model.
//! - The prompt is π0.5's `Task: <command>, State: <bins>;\nAction: ` with the normalised state.
//! - Order and randomness are functions of (seed, step): batch `step` always holds the same
//!   samples with the same command dropout, noise and flow times, so a resumed run continues
//!   exactly (SplitMix-seeded ChaCha per step; an epoch is a seeded permutation).

use burn::prelude::*;
use pidrive_core::norm::{NormError, NormStats};
use pidrive_core::sample::Sample;
use pidrive_core::scene::{Command, EgoState};
use pidrive_data::SplitReader;
use pidrive_model::prompt::{Tokenizer, prompt_text};
use pidrive_model::{Observation, Pi05Config};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Beta, Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Normalisation of the model's inputs and outputs, saved as `norm_stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelNorm {
    /// Ego state channels (`EgoState::FIELDS`).
    pub state: NormStats,
    /// Action channels: acceleration, curvature.
    pub actions: NormStats,
}

impl ModelNorm {
    pub fn fit(samples: &[Sample]) -> Result<Self, NormError> {
        let states: Vec<Vec<f64>> = samples.iter().map(|s| s.ego_state.to_array().to_vec()).collect();
        let actions: Vec<Vec<f64>> = samples.iter().flat_map(|s| s.actions.iter().map(|a| a.to_vec())).collect();
        Ok(Self {
            state: NormStats::fit(&EgoState::FIELDS, &states)?,
            actions: NormStats::fit(&["accel_mps2", "curvature_per_m"], &actions)?,
        })
    }

    /// A short id of the stats (the server's metadata carries it).
    pub fn id(&self) -> String {
        let text = serde_json::to_string(self).expect("stats serialise");
        let h = text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
        format!("{h:016x}")
    }

    pub fn normalise_actions(&self, actions: &[[f64; 2]]) -> Vec<f32> {
        actions.iter().flat_map(|a| self.actions.quantile_normalise(a).expect("2 channels")).map(|v| v as f32).collect()
    }

    pub fn unnormalise_actions(&self, flat: &[f32]) -> Vec<[f64; 2]> {
        flat.chunks_exact(2)
            .map(|c| {
                let v = self.actions.quantile_unnormalise(&[c[0] as f64, c[1] as f64]).expect("2 channels");
                [v[0], v[1]]
            })
            .collect()
    }
}

/// A sample in memory, image already at the model's resolution.
#[derive(Clone, Debug)]
pub struct Prepared {
    pub sample: Sample,
    /// RGB8, `size × size × 3`.
    pub rgb: Vec<u8>,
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

/// Bilinear resize of RGB8 to `size × size` (align_corners = false, as torch's interpolate).
pub fn resize_rgb(w: u32, h: u32, rgb: &[u8], size: usize) -> Vec<u8> {
    if w as usize == size && h as usize == size {
        return rgb.to_vec();
    }
    let (w, h) = (w as usize, h as usize);
    let mut out = vec![0u8; size * size * 3];
    let (sx, sy) = (w as f64 / size as f64, h as f64 / size as f64);
    for y in 0..size {
        let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..size {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + c] as f64;
                let v = p(x0, y0) * (1.0 - tx) * (1.0 - ty)
                    + p(x1, y0) * tx * (1.0 - ty)
                    + p(x0, y1) * (1.0 - tx) * ty
                    + p(x1, y1) * tx * ty;
                out[(y * size + x) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// Loads a whole split into memory at the model's image size.
pub fn load_split(dir: &Path, split: &str, image_size: usize, limit: Option<usize>) -> anyhow::Result<Vec<Prepared>> {
    let reader = SplitReader::open(dir, split)?;
    let mut out = Vec::with_capacity(reader.len());
    for s in reader.iter() {
        let s = s?;
        let (w, h, rgb) = decode_png(&s.image_png).map_err(|e| anyhow::anyhow!("{}: {e}", s.clip_id))?;
        out.push(Prepared { rgb: resize_rgb(w, h, &rgb, image_size), sample: s });
        if limit.is_some_and(|l| out.len() >= l) {
            break;
        }
    }
    anyhow::ensure!(!out.is_empty(), "split {split:?} of {} is empty", dir.display());
    Ok(out)
}

/// Host-side batch, ready to become tensors on any device.
pub struct HostBatch {
    pub images: Vec<f32>,
    pub image_size: usize,
    pub tokens: Vec<Vec<u32>>,
    pub token_mask: Vec<Vec<bool>>,
    /// Normalised actions `[B, H, 2]` flattened.
    pub actions: Vec<f32>,
    pub noise: Vec<f32>,
    pub time: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
}

impl HostBatch {
    pub fn batch_size(&self) -> usize {
        self.time.len()
    }

    pub fn observation(&self, device: &Device) -> Observation {
        let (b, s) = (self.batch_size(), self.image_size);
        Observation {
            images: vec![Tensor::<4>::from_data(TensorData::new(self.images.clone(), [b, 3, s, s]), device)],
            image_masks: vec![vec![true; b]],
            tokens: self.tokens.clone(),
            token_mask: self.token_mask.clone(),
        }
    }

    pub fn actions(&self, device: &Device) -> Tensor<3> {
        Tensor::<3>::from_data(
            TensorData::new(self.actions.clone(), [self.batch_size(), self.horizon, self.action_dim]),
            device,
        )
    }

    pub fn noise(&self, device: &Device) -> Tensor<3> {
        Tensor::<3>::from_data(
            TensorData::new(self.noise.clone(), [self.batch_size(), self.horizon, self.action_dim]),
            device,
        )
    }
}

/// Options of batch assembly.
#[derive(Clone, Debug)]
pub struct BatchOptions {
    pub command_dropout: f64,
    pub time_beta: (f64, f64),
    /// Replace the camera by a black frame (the blind-policy ablation).
    pub blank_images: bool,
    /// Replace every command by `drive` (the no-command ablation).
    pub drop_all_commands: bool,
}

/// The RNG of one step of one stream (train, eval) — the only source of randomness.
pub fn step_rng(seed: u64, stream: u64, step: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.wrapping_mul(0xBF58_476D_1CE4_E5B9),
    )
}

/// Indices of training batch `step`: consecutive slices of seeded per-epoch permutations.
pub fn batch_indices(n: usize, batch: usize, seed: u64, step: usize) -> Vec<usize> {
    let per_epoch = n.div_ceil(batch).max(1);
    let epoch = step / per_epoch;
    let within = step % per_epoch;
    let mut perm: Vec<usize> = (0..n).collect();
    perm.shuffle(&mut step_rng(seed, 1, epoch as u64));
    (0..batch).map(|k| perm[(within * batch + k) % n]).collect()
}

/// The π0.5 text of a sample: its command (or `drive`) and its discretised normalised state.
pub fn prompt_for(sample: &Sample, command: Command, norm: &ModelNorm) -> String {
    let state = norm.state.quantile_normalise(&sample.ego_state.to_array()).expect("4 channels");
    prompt_text(command.as_str(), &state)
}

/// Assembles a batch from `indices` with randomness from `rng`.
pub fn assemble(
    data: &[Prepared],
    indices: &[usize],
    cfg: &Pi05Config,
    norm: &ModelNorm,
    tokenizer: &dyn Tokenizer,
    opts: &BatchOptions,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<HostBatch> {
    let s = cfg.vision.image_size;
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let mut images = Vec::with_capacity(indices.len() * 3 * s * s);
    let (mut tokens, mut token_mask, mut actions) = (Vec::new(), Vec::new(), Vec::new());
    for &i in indices {
        let p = &data[i];
        anyhow::ensure!(p.rgb.len() == s * s * 3, "{}: image is not {s}×{s}", p.sample.clip_id);
        // CHW in [−1, 1].
        for c in 0..3 {
            for px in 0..s * s {
                images.push(if opts.blank_images { -1.0 } else { p.rgb[px * 3 + c] as f32 / 255.0 * 2.0 - 1.0 });
            }
        }
        let dropped = opts.drop_all_commands || rng.random_bool(opts.command_dropout);
        let command = if dropped { Command::Drive } else { p.sample.command };
        let t = tokenizer.encode_padded(&prompt_for(&p.sample, command, norm), cfg.max_tokens)?;
        tokens.push(t.ids);
        token_mask.push(t.mask);
        anyhow::ensure!(
            p.sample.actions.len() == h && d == 2,
            "{}: {} actions, model horizon {h} × {d}",
            p.sample.clip_id,
            p.sample.actions.len()
        );
        actions.extend(norm.normalise_actions(&p.sample.actions));
    }
    let b = indices.len();
    let noise: Vec<f32> = (0..b * h * d).map(|_| StandardNormal.sample(rng)).collect();
    let beta = Beta::new(opts.time_beta.0, opts.time_beta.1).map_err(|e| anyhow::anyhow!("time beta: {e}"))?;
    // openpi `sample_time`: Beta(1.5, 1)·0.999 + 0.001 (t = 1 is noise).
    let time: Vec<f32> = (0..b).map(|_| (beta.sample(rng) * 0.999 + 0.001) as f32).collect();
    Ok(HostBatch { images, image_size: s, tokens, token_mask, actions, noise, time, horizon: h, action_dim: d })
}
