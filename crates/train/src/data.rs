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
use pidrive_core::sample::Sample;
use pidrive_core::scene::Command;
use pidrive_data::SplitReader;
pub use pidrive_model::policy::{ModelNorm, decode_png, prompt_with_channels, push_chw, resize_rgb};
use pidrive_model::prompt::Tokenizer;
use pidrive_model::{Observation, Pi05Config};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// A sample in memory, images already at the model's resolution.
#[derive(Clone, Debug)]
pub struct LoadedSample {
    pub sample: Sample,
    /// RGB8, `size × size × 3`.
    pub rgb: Vec<u8>,
    /// The earlier frame (`Sample::prev_image_png`), where the data hold one.
    pub prev_rgb: Option<Vec<u8>>,
}

impl LoadedSample {
    /// A sample's frames at `image_size`.
    pub fn new(sample: Sample, image_size: usize) -> anyhow::Result<Self> {
        let (rgb, prev_rgb) = pidrive_model::policy::sample_frames(&sample, image_size)?;
        Ok(Self { sample, rgb, prev_rgb })
    }
}

/// Loads a whole split into memory at the model's image size.
pub fn load_split(
    dir: &Path,
    split: &str,
    image_size: usize,
    limit: Option<usize>,
) -> anyhow::Result<Vec<LoadedSample>> {
    let reader = SplitReader::open(dir, split)?;
    let mut out = Vec::with_capacity(reader.len());
    for s in reader.iter() {
        out.push(LoadedSample::new(s?, image_size)?);
        if limit.is_some_and(|l| out.len() >= l) {
            break;
        }
    }
    anyhow::ensure!(!out.is_empty(), "split {split:?} of {} is empty", dir.display());
    Ok(out)
}

/// Host-side batch, ready to become tensors on any device.
#[derive(Clone, Debug)]
pub struct HostBatch {
    pub images: Vec<f32>,
    /// A two-frame model's earlier frames (`[B, 3, S, S]`, black where a sample has none: see
    /// `prev_present`); empty for a one-frame model.
    pub prev_images: Vec<f32>,
    pub prev_present: Vec<bool>,
    pub image_size: usize,
    pub tokens: Vec<Vec<u32>>,
    pub token_mask: Vec<Vec<bool>>,
    /// Normalised actions `[B, H, 2]` flattened.
    pub actions: Vec<f32>,
    pub noise: Vec<f32>,
    pub time: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    /// The command each prompt carries (after dropout).
    pub commands: Vec<Command>,
    /// Per sample, the token ids of its meta-action words `[lateral, longitudinal]`
    /// (`meta_words`), the targets of the language-head loss.
    pub meta_words: Vec<[u32; 2]>,
    /// Per-sample weights of the flow loss, averaging 1 over the batch (`keyframe_weights`);
    /// empty: every sample weighs 1.
    pub sample_weights: Vec<f32>,
}

impl HostBatch {
    pub fn batch_size(&self) -> usize {
        self.time.len()
    }

    /// The rows `r` of the batch: one data-parallel replica's shard.
    pub fn rows(&self, r: std::ops::Range<usize>) -> HostBatch {
        let img = 3 * self.image_size * self.image_size;
        let hd = self.horizon * self.action_dim;
        let (prev_images, prev_present) = if self.prev_images.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            (self.prev_images[r.start * img..r.end * img].to_vec(), self.prev_present[r.clone()].to_vec())
        };
        HostBatch {
            images: self.images[r.start * img..r.end * img].to_vec(),
            prev_images,
            prev_present,
            image_size: self.image_size,
            tokens: self.tokens[r.clone()].to_vec(),
            token_mask: self.token_mask[r.clone()].to_vec(),
            actions: self.actions[r.start * hd..r.end * hd].to_vec(),
            noise: self.noise[r.start * hd..r.end * hd].to_vec(),
            time: self.time[r.clone()].to_vec(),
            horizon: self.horizon,
            action_dim: self.action_dim,
            commands: self.commands[r.clone()].to_vec(),
            meta_words: self.meta_words[r.clone()].to_vec(),
            sample_weights: if self.sample_weights.is_empty() { Vec::new() } else { self.sample_weights[r].to_vec() },
        }
    }

    pub fn observation(&self, device: &Device) -> Observation {
        let (b, s) = (self.batch_size(), self.image_size);
        let mut images = vec![Tensor::<4>::from_data(TensorData::new(self.images.clone(), [b, 3, s, s]), device)];
        let mut image_masks = vec![vec![true; b]];
        if !self.prev_images.is_empty() {
            images.push(Tensor::<4>::from_data(TensorData::new(self.prev_images.clone(), [b, 3, s, s]), device));
            image_masks.push(self.prev_present.clone());
        }
        Observation { images, image_masks, tokens: self.tokens.clone(), token_mask: self.token_mask.clone() }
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

/// The lateral meta-action words, in the order of the language head's 3-way choice.
pub const LATERAL_WORDS: [&str; 3] = ["left", "straight", "right"];
/// The longitudinal meta-action words.
pub const LONGITUDINAL_WORDS: [&str; 3] = ["go", "keep", "stop"];

/// The expert's meta-action over the chunk, as two words of the built-in vocabulary: where the
/// car is 6.4 s on (`left` / `right` of 1.5 m, else `straight`) and how its speed goes (mean
/// acceleration below −0.4 m/s² `stop`, above 0.2 m/s² `go`, else `keep`). The text target of
/// the backbone's language head (`TrainConfig::meta_loss_weight`): π0.5 co-trains its VLM on
/// text, and this is the driving subtask it can name from the image.
pub fn meta_words(sample: &Sample) -> [&'static str; 2] {
    let y = sample.future.last().map_or(0.0, |p| p.y);
    let lateral = if y > 1.5 {
        "left"
    } else if y < -1.5 {
        "right"
    } else {
        "straight"
    };
    let n = sample.actions.len().max(1) as f64;
    let mean_accel = sample.actions.iter().map(|a| a[0]).sum::<f64>() / n;
    let longitudinal = if mean_accel < -0.4 {
        "stop"
    } else if mean_accel > 0.2 {
        "go"
    } else {
        "keep"
    };
    [lateral, longitudinal]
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
    /// Jitter each image's colours (`color_jitter`), drawing from the batch's RNG.
    pub color_jitter: bool,
    /// Fraction of samples whose prompt holds the speed alone (`TrainConfig::state_dropout`);
    /// drawn from the batch's RNG only when above 0, so other runs' batches stay as they were.
    pub state_dropout: f64,
    /// α of `keyframe_weights` (`TrainConfig::keyframe_weight`); 0: every sample weighs 1.
    pub keyframe_weight: f64,
}

impl BatchOptions {
    /// Batches as they are: no command dropout, no ablation, no augmentation — evaluation's and
    /// post-training's; trainers override the fields they use.
    pub fn plain(time_beta: (f64, f64)) -> Self {
        Self {
            command_dropout: 0.0,
            time_beta,
            blank_images: false,
            drop_all_commands: false,
            color_jitter: false,
            state_dropout: 0.0,
            keyframe_weight: 0.0,
        }
    }
}

/// Label steps over which `keyframe_change` compares the label with the state: the first
/// second of the chunk, what a 10 Hz closed loop executes before it replans ten times.
pub const KEYFRAME_STEPS: usize = 10;

/// How much the label departs from continuing the ego's current motion (DESIGN.md §4,
/// keyframes): the mean normalised (a, κ) of the label's first `KEYFRAME_STEPS` steps against
/// the state's measured acceleration and curvature, in σ of each action channel, summed. Near 0
/// where the expert keeps doing what it did; large where it starts to brake or to steer.
pub fn keyframe_change(sample: &Sample, norm: &ModelNorm) -> f64 {
    let n = sample.actions.len().min(KEYFRAME_STEPS);
    if n == 0 {
        return 0.0;
    }
    let state = norm.normalise_actions(&[[sample.ego_state.accel_mps2, sample.ego_state.curvature_per_m]]);
    let label = norm.normalise_actions(&sample.actions[..n]);
    (0..2)
        .map(|c| {
            let mean = label.iter().skip(c).step_by(2).map(|&v| v as f64).sum::<f64>() / n as f64;
            (mean - state[c] as f64).abs()
        })
        .sum()
}

/// Keyframe weights of a batch (Wen et al. 2021, keyframe-focused imitation against the
/// copycat shortcut): w_i ∝ 1 + α·min(`keyframe_change`_i, 10), scaled to average 1 over the
/// batch, so the loss keeps its scale and data-parallel shards still sum to the whole batch's.
pub fn keyframe_weights(samples: &[&Sample], norm: &ModelNorm, alpha: f64) -> Vec<f32> {
    let raw: Vec<f64> = samples.iter().map(|s| 1.0 + alpha * keyframe_change(s, norm).min(10.0)).collect();
    let mean = raw.iter().sum::<f64>() / raw.len().max(1) as f64;
    raw.iter().map(|w| (w / mean) as f32).collect()
}

/// Brightness, contrast and saturation ranges of `color_jitter` (openpi's training augmentation
/// of its camera images, augmax `ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5)`).
pub const JITTER: [f32; 3] = [0.3, 0.4, 0.5];

/// Photometric jitter of one CHW image in [−1, 1], in place: in [0, 1], brightness × b, then
/// contrast about the image's mean grey × c, then saturation about each pixel's grey × s, clamped.
/// `b = c = s = 1` leaves the image as it was.
pub fn jitter_with(chw: &mut [f32], b: f32, c: f32, s: f32) {
    let n = chw.len() / 3;
    let grey = |x: &[f32], i: usize| 0.299 * x[i] + 0.587 * x[n + i] + 0.114 * x[2 * n + i];
    for v in chw.iter_mut() {
        *v = ((*v + 1.0) * 0.5 * b).clamp(0.0, 1.0);
    }
    let mean = (0..n).map(|i| grey(chw, i)).sum::<f32>() / n.max(1) as f32;
    for v in chw.iter_mut() {
        *v = (mean + (*v - mean) * c).clamp(0.0, 1.0);
    }
    for i in 0..n {
        let g = grey(chw, i);
        for ch in 0..3 {
            let v = &mut chw[ch * n + i];
            *v = (g + (*v - g) * s).clamp(0.0, 1.0);
        }
    }
    for v in chw.iter_mut() {
        *v = *v * 2.0 - 1.0;
    }
}

/// `jitter_with` at factors drawn uniformly from 1 ± `JITTER`.
pub fn color_jitter(chw: &mut [f32], rng: &mut ChaCha8Rng) {
    let [b, c, s] = JITTER.map(|r| rng.random_range(1.0 - r..=1.0 + r));
    jitter_with(chw, b, c, s);
}

/// `n` rows cut into `k` contiguous shards, as even as possible (the first ones one row longer).
pub fn shards(n: usize, k: usize) -> Vec<std::ops::Range<usize>> {
    let k = k.clamp(1, n.max(1));
    let (base, extra) = (n / k, n % k);
    let mut start = 0;
    (0..k)
        .map(|i| {
            let len = base + usize::from(i < extra);
            start += len;
            start - len..start
        })
        .collect()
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

/// A lead this near ahead (m along the lane, `scene::lead_distance`) makes a clip one that
/// `lead_oversample` draws more often: the expert brakes for a standing car from 50–70 m.
pub const LEAD_NEAR_M: f64 = 60.0;

/// The order an epoch draws `data` from: every index once, and `lead_oversample` times where
/// the clip has a lead within `LEAD_NEAR_M` (`batch_indices` permutes positions of this list).
pub fn oversampled_order(data: &[LoadedSample], lead_oversample: usize) -> Vec<usize> {
    data.iter()
        .enumerate()
        .flat_map(|(i, p)| {
            let near = crate::scene::lead_distance(&p.sample).is_some_and(|d| d <= LEAD_NEAR_M);
            std::iter::repeat_n(i, if near { lead_oversample } else { 1 })
        })
        .collect()
}

/// Appends one frame to a batch's images: black where the camera is blanked or the frame is
/// absent, else CHW in [−1, 1], colour-jittered where asked for.
fn push_frame(images: &mut Vec<f32>, rgb: Option<&[u8]>, s: usize, opts: &BatchOptions, rng: &mut ChaCha8Rng) {
    let n = images.len();
    match rgb {
        Some(rgb) if !opts.blank_images => {
            push_chw(rgb, images);
            if opts.color_jitter {
                color_jitter(&mut images[n..], rng);
            }
        }
        _ => images.extend(std::iter::repeat_n(-1.0, 3 * s * s)),
    }
}

/// Assembles a batch from `indices` with randomness from `rng`.
pub fn assemble(
    data: &[LoadedSample],
    indices: &[usize],
    cfg: &Pi05Config,
    norm: &ModelNorm,
    tokenizer: &dyn Tokenizer,
    opts: &BatchOptions,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<HostBatch> {
    let s = cfg.vision.image_size;
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    anyhow::ensure!((1..=2).contains(&cfg.num_images), "a policy reads 1 or 2 camera frames, not {}", cfg.num_images);
    let two_frames = cfg.num_images == 2;
    let mut images = Vec::with_capacity(indices.len() * 3 * s * s);
    let (mut prev_images, mut prev_present) = (Vec::new(), Vec::new());
    let (mut tokens, mut token_mask, mut actions, mut commands) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut meta = Vec::with_capacity(indices.len());
    let vocab = pidrive_model::prompt::BuiltinVocab::new();
    for &i in indices {
        let p = &data[i];
        anyhow::ensure!(p.rgb.len() == s * s * 3, "{}: image is not {s}×{s}", p.sample.clip_id);
        // CHW in [−1, 1]; a blanked camera is black. The earlier frame gets the same jitter.
        let mut jitter_rng = rng.clone();
        push_frame(&mut images, Some(&p.rgb), s, opts, rng);
        if two_frames {
            let prev = p.prev_rgb.as_deref();
            anyhow::ensure!(
                prev.is_none_or(|f| f.len() == s * s * 3),
                "{}: earlier image is not {s}×{s}",
                p.sample.clip_id
            );
            push_frame(&mut prev_images, prev, s, opts, &mut jitter_rng);
            prev_present.push(prev.is_some());
        }
        let dropped = opts.drop_all_commands || rng.random_bool(opts.command_dropout);
        let command = if dropped { Command::Drive } else { p.sample.command };
        let speed_only = opts.state_dropout > 0.0 && rng.random_bool(opts.state_dropout);
        let channels = if speed_only { 1 } else { norm.prompt_state_channels };
        let prompt = prompt_with_channels(&p.sample.ego_state, command, norm, channels);
        let t = tokenizer.encode_padded(&prompt, cfg.max_tokens)?;
        tokens.push(t.ids);
        token_mask.push(t.mask);
        commands.push(command);
        anyhow::ensure!(
            p.sample.actions.len() == h && d == 2,
            "{}: {} actions, model horizon {h} × {d}",
            p.sample.clip_id,
            p.sample.actions.len()
        );
        actions.extend(norm.normalise_actions(&p.sample.actions));
        meta.push(meta_words(&p.sample).map(|w| vocab.id(w)));
    }
    let b = indices.len();
    let sample_weights = if opts.keyframe_weight > 0.0 {
        let samples: Vec<&Sample> = indices.iter().map(|&i| &data[i].sample).collect();
        keyframe_weights(&samples, norm, opts.keyframe_weight)
    } else {
        Vec::new()
    };
    // openpi `sample_noise` and `sample_time` (t = 1 is noise): one draw per sample.
    let crate::rollout::FlowDraws { noise, t: time, .. } =
        crate::rollout::FlowDraws::sample(b, 1, h * d, opts.time_beta, rng)?;
    Ok(HostBatch {
        images,
        prev_images,
        prev_present,
        image_size: s,
        tokens,
        token_mask,
        actions,
        noise,
        time,
        horizon: h,
        action_dim: d,
        commands,
        meta_words: meta,
        sample_weights,
    })
}
