//! π0.5: PaliGemma (SigLIP + Gemma backbone) and a Gemma action expert joined layer by layer in
//! one attention (openpi `pi0.py` with `pi05=True`; LeRobot `PI05Pytorch`).
//!
//! Flow-time convention (invariant): **openpi's**, t = 1 is noise: x_t = t·ε + (1 − t)·a, the
//! target velocity u = ε − a, sampling integrates from t = 1 to 0 with dt = −1/N. The paper's τ is
//! 1 − t (a_τ = τ·a + (1 − τ)·ε, u_paper = a − ε = −u). Checkpoints are openpi's, so nothing is
//! converted at the boundary; `flow` documents the mapping for RL/DPO code.
//!
//! Attention: prefix tokens (images, then text) attend bidirectionally among valid prefix tokens
//! and never see the actions; the H action tokens form one block that sees the valid prefix and
//! each other (`make_att_2d_masks` with ar = [0…0, 1, 0…0]). Positions are cumsum(valid) − 1.

use crate::config::{Pi05Config, TIME_MAX_PERIOD, TIME_MIN_PERIOD};
use crate::gemma::GemmaTower;
use crate::nn::{Linear, apply_rope, attention, mask_bias, rope_tables};
use crate::vision::SiglipVision;
use crate::weights::{Export, Init, Vb, Weights, WeightsError};
use burn::module::{Module, Param};
use burn::prelude::*;
use burn::tensor::activation::silu;

/// Checkpoint key prefixes (LeRobot `PI05Pytorch.state_dict()`).
pub const VISION_KEY: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
pub const PROJECTOR_KEY: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
pub const BACKBONE_KEY: &str = "paligemma_with_expert.paligemma.model.language_model";
/// The text embedding, stored only under the tied `lm_head` name in `pi05_base` (LeRobot #2307).
pub const EMBED_KEY: &str = "paligemma_with_expert.paligemma.lm_head.weight";
/// The untied name some exports use for the same tensor.
pub const EMBED_ALIAS_KEY: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
pub const EXPERT_KEY: &str = "paligemma_with_expert.gemma_expert.model";
/// The action expert's language-model head: in the checkpoint, never read.
pub const EXPERT_LM_HEAD_KEY: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// Model inputs, LeRobot's argument layout.
#[derive(Clone, Debug)]
pub struct Observation {
    /// Per camera: `[B, 3, H, W]` in [−1, 1].
    pub images: Vec<Tensor<4>>,
    /// Per camera: which batch rows have this image.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B][L]` prompt token ids and their validity.
    pub tokens: Vec<Vec<u32>>,
    pub token_mask: Vec<Vec<bool>>,
}

impl Observation {
    pub fn batch_size(&self) -> usize {
        self.tokens.len()
    }
}

/// The prefix of one forward: embeddings `[B, L, W]` and validity `[B][L]`.
pub struct Prefix {
    pub embs: Tensor<3>,
    pub pad: Vec<Vec<bool>>,
}

/// Prefix keys and values per layer (after RoPE), `[B, Nkv, L, Dh]`: computed once per
/// observation and reused at every denoising step.
#[derive(Clone)]
pub struct PrefixCache {
    pub keys: Vec<Tensor<4>>,
    pub values: Vec<Tensor<4>>,
    pub pad: Vec<Vec<bool>>,
    /// What every denoising step over this prefix shares (the suffix's mask bias and RoPE
    /// tables), built by the first step.
    suffix: std::sync::OnceLock<SuffixFrame>,
}

/// The step-invariant inputs of `denoise_step` for a horizon of `horizon` actions: the additive
/// bias `[B, 1, H, L + H]` and the suffix positions' RoPE tables `[B, 1, H, Dh]`.
#[derive(Clone)]
struct SuffixFrame {
    horizon: usize,
    bias: Tensor<4>,
    cos: Tensor<4>,
    sin: Tensor<4>,
}

impl PrefixCache {
    /// The cache of batch rows `rows` (a row may repeat): the candidates and flow draws of one
    /// scene share its prefix. On an autodiff device the gradient flows back to the shared rows.
    pub fn select(&self, rows: &[usize]) -> PrefixCache {
        let device = self.keys[0].device();
        let idx = Tensor::<1, Int>::from_data(
            TensorData::new(rows.iter().map(|&r| r as i64).collect::<Vec<_>>(), [rows.len()]),
            &device,
        );
        PrefixCache {
            keys: self.keys.iter().map(|k| k.clone().select(0, idx.clone())).collect(),
            values: self.values.iter().map(|v| v.clone().select(0, idx.clone())).collect(),
            pad: rows.iter().map(|&r| self.pad[r].clone()).collect(),
            suffix: std::sync::OnceLock::new(),
        }
    }

    /// Suffix rows see the valid prefix and the whole suffix block; their positions continue
    /// after the valid prefix tokens.
    fn suffix_frame(&self, horizon: usize, head_dim: usize, device: &Device) -> SuffixFrame {
        let (b, lp) = (self.pad.len(), self.pad[0].len());
        let mut allowed = Vec::with_capacity(b * horizon * (lp + horizon));
        for row in &self.pad {
            for _ in 0..horizon {
                allowed.extend_from_slice(row);
                allowed.extend(std::iter::repeat_n(true, horizon));
            }
        }
        let bias = mask_bias(&allowed, b, horizon, lp + horizon, device);
        let pos: Vec<Vec<i64>> = self
            .pad
            .iter()
            .map(|row| {
                let offset = row.iter().filter(|v| **v).count() as i64;
                (0..horizon as i64).map(|i| offset + i).collect()
            })
            .collect();
        let (cos, sin) = rope_tables(&pos, head_dim, device);
        SuffixFrame { horizon, bias, cos, sin }
    }
}

#[derive(Module, Debug)]
pub struct Pi05 {
    pub vision: SiglipVision,
    pub projector: Linear,
    /// `[vocab, W]`, tied with the (unused) language-model head.
    pub embed_tokens: Param<Tensor<2>>,
    pub backbone: GemmaTower,
    pub expert: GemmaTower,
    pub action_in_proj: Linear,
    pub action_out_proj: Linear,
    pub time_mlp_in: Linear,
    pub time_mlp_out: Linear,
    #[module(skip)]
    pub cfg: Pi05Config,
}

/// `make_att_2d_masks`: token i may attend j iff cumsum(ar)[j] ≤ cumsum(ar)[i] and both valid.
/// Returns `[B][S][S]` flattened.
pub fn make_att_2d_masks(pad: &[Vec<bool>], ar: &[bool]) -> Vec<bool> {
    let s = ar.len();
    let mut cum = Vec::with_capacity(s);
    let mut c = 0;
    for &a in ar {
        c += a as i32;
        cum.push(c);
    }
    let mut out = Vec::with_capacity(pad.len() * s * s);
    for row in pad {
        for i in 0..s {
            for j in 0..s {
                out.push(cum[j] <= cum[i] && row[i] && row[j]);
            }
        }
    }
    out
}

/// cumsum(valid) − 1 per row.
pub fn positions(pad: &[Vec<bool>]) -> Vec<Vec<i64>> {
    pad.iter()
        .map(|row| {
            let mut c = 0i64;
            row.iter()
                .map(|v| {
                    c += *v as i64;
                    c - 1
                })
                .collect()
        })
        .collect()
}

/// openpi `posemb_sincos` / LeRobot `create_sinusoidal_pos_embedding`, in f64 then cast.
pub fn time_embedding(t: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let fraction = if half > 1 { i as f64 / (half - 1) as f64 } else { 0.0 };
            let period = TIME_MIN_PERIOD * (TIME_MAX_PERIOD / TIME_MIN_PERIOD).powf(fraction);
            let x = 1.0 / period * 2.0 * std::f64::consts::PI * ti as f64;
            sin.push(x.sin() as f32);
            cos.push(x.cos() as f32);
        }
        out.extend(sin);
        out.extend(cos);
    }
    out
}

impl Pi05 {
    /// Builds the model from a checkpoint in the LeRobot layout or from a seeded random init.
    /// With a file, every key must be used (the expert's `lm_head` excepted) and none missing.
    pub fn new(cfg: &Pi05Config, weights: &Weights) -> Result<Self, WeightsError> {
        cfg.validate().map_err(|e| WeightsError::Config(e.to_string()))?;
        let vb = weights.root();
        let model = Self::build(cfg, &vb)?;
        weights.finish()?;
        Ok(model)
    }

    /// From a checkpoint map in which keys under `reinit` may be missing (drawn fresh), e.g. the
    /// 32-dim action projections of `pi05_base` dropped for the 2-dim driving action space.
    pub fn new_reinit(
        cfg: &Pi05Config,
        map: crate::weights::TensorMap,
        reinit: &[&str],
        seed: u64,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        Self::new(cfg, &Self::checkpoint_weights(map, device).reinit(reinit, seed))
    }

    /// A checkpoint map read by the LeRobot layout's rules: the text embedding, tied to the
    /// language-model head, under either of its names (`pi05_base` stores only the `lm_head` one,
    /// LeRobot #2307; other exports the `embed_tokens` one, some both), and the expert's unused
    /// `lm_head` ignored.
    pub fn checkpoint_weights(map: crate::weights::TensorMap, device: &Device) -> Weights {
        Weights::from_map(map, device)
            .with_alias(EMBED_KEY, EMBED_ALIAS_KEY)
            .ignoring(&[EXPERT_LM_HEAD_KEY, EMBED_ALIAS_KEY])
    }

    /// A checkpoint file (`model.safetensors`) read by `checkpoint_weights`' rules.
    pub fn checkpoint_file(path: &std::path::Path, device: &Device) -> Result<Weights, WeightsError> {
        Ok(Self::checkpoint_weights(crate::weights::read_safetensors(path)?, device))
    }

    pub fn build(cfg: &Pi05Config, vb: &Vb) -> Result<Self, WeightsError> {
        let (w, we) = (cfg.paligemma.width, cfg.action_expert.width);
        Ok(Self {
            vision: SiglipVision::new(&vb.pp(VISION_KEY), &cfg.vision)?,
            projector: Linear::new(&vb.pp(PROJECTOR_KEY), cfg.vision.hidden_size, w, true)?,
            embed_tokens: vb.param(EMBED_KEY, [cfg.vocab_size, w], Init::Normal(1.0 / (w as f64).sqrt()))?,
            backbone: GemmaTower::new(&vb.pp(BACKBONE_KEY), &cfg.paligemma, None)?,
            expert: GemmaTower::new(&vb.pp(EXPERT_KEY), &cfg.action_expert, Some(we))?,
            action_in_proj: Linear::new(&vb.pp("action_in_proj"), cfg.action_dim, we, true)?,
            action_out_proj: Linear::new(&vb.pp("action_out_proj"), we, cfg.action_dim, true)?,
            time_mlp_in: Linear::new(&vb.pp("time_mlp_in"), we, we, true)?,
            time_mlp_out: Linear::new(&vb.pp("time_mlp_out"), we, we, true)?,
            cfg: cfg.clone(),
        })
    }

    pub fn device(&self) -> Device {
        self.action_in_proj.weight.val().device()
    }

    /// Overwrites text-embedding rows `first..first + rows.len() / W` with `rows` (`[n, W]`).
    /// `rows` are in the units the forward pass sees after its ×√W text scale, so they are
    /// stored divided by √W. Seeds the built-in vocabulary's state-bin tokens with
    /// `BuiltinVocab::number_code`.
    pub fn with_token_rows(mut self, first: usize, rows: &[f32]) -> Self {
        let w = self.cfg.paligemma.width;
        assert!(rows.len().is_multiple_of(w), "token rows must be a multiple of the width {w}");
        let n = rows.len() / w;
        assert!(first + n <= self.cfg.vocab_size, "token rows {first}..{} past the vocabulary", first + n);
        let old = self.embed_tokens.val();
        let device = old.device();
        let mut values: Vec<f32> = old.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 embedding");
        let scale = 1.0 / (w as f32).sqrt();
        for (dst, src) in values[first * w..(first + n) * w].iter_mut().zip(rows) {
            *dst = src * scale;
        }
        let id = self.embed_tokens.id;
        let t = Tensor::<2>::from_data(TensorData::new(values, [self.cfg.vocab_size, w]), &device);
        let mut p = Param::from_tensor(t);
        p.id = id;
        self.embed_tokens = p;
        self
    }

    /// All weights in the LeRobot layout (LoRA merged), ready to save.
    pub fn export(&self) -> Export {
        let mut out = Export::default();
        self.vision.export(VISION_KEY, &mut out);
        self.projector.export(PROJECTOR_KEY, &mut out);
        out.put(EMBED_KEY.to_string(), &self.embed_tokens.val());
        self.backbone.export(BACKBONE_KEY, &mut out);
        self.expert.export(EXPERT_KEY, &mut out);
        for (name, l) in [
            ("action_in_proj", &self.action_in_proj),
            ("action_out_proj", &self.action_out_proj),
            ("time_mlp_in", &self.time_mlp_in),
            ("time_mlp_out", &self.time_mlp_out),
        ] {
            l.export(name, &mut out);
        }
        out
    }

    /// Images with SigLIP (+ projector, unscaled), then text embeddings × √W.
    pub fn embed_prefix(&self, obs: &Observation) -> Prefix {
        let b = obs.batch_size();
        let device = self.device();
        let mut embs = Vec::new();
        let mut pad: Vec<Vec<bool>> = vec![Vec::new(); b];
        for (img, mask) in obs.images.iter().zip(&obs.image_masks) {
            let e = self.projector.forward(self.vision.forward(img.clone()));
            let n = e.dims()[1];
            embs.push(e);
            for (row, &m) in pad.iter_mut().zip(mask) {
                row.extend(std::iter::repeat_n(m, n));
            }
        }
        let l = obs.tokens[0].len();
        let ids: Vec<i64> = obs.tokens.iter().flatten().map(|&t| t as i64).collect();
        let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [b * l]), &device);
        let w = self.cfg.paligemma.width;
        let lang: Tensor<3> = self.embed_tokens.val().select(0, ids).reshape([b, l, w]);
        embs.push(lang.mul_scalar((w as f64).sqrt()));
        for (row, m) in pad.iter_mut().zip(&obs.token_mask) {
            row.extend_from_slice(m);
        }
        Prefix { embs: Tensor::cat(embs, 1), pad }
    }

    /// The flow-time condition: sin/cos → time_mlp_in → swish → time_mlp_out → swish. `[B, We]`.
    pub fn time_condition(&self, t: &[f32]) -> Tensor<2> {
        let we = self.cfg.action_expert.width;
        let emb = Tensor::<2>::from_data(TensorData::new(time_embedding(t, we), [t.len(), we]), &self.device());
        silu(self.time_mlp_out.forward(silu(self.time_mlp_in.forward(emb))))
    }

    /// Both experts through every layer with one joint attention. Returns the final-normed
    /// outputs `(prefix [B, L, W], suffix [B, H, We])`.
    ///
    /// Without `keep_prefix` the last layer's prefix half (its output projection, MLP and the
    /// final norm) is not built: nothing reads it, and on the autodiff device such a dead branch
    /// is a graph that backward never visits (DESIGN.md §4).
    fn joint_forward(
        &self,
        prefix: Tensor<3>,
        suffix: Tensor<3>,
        bias: &Tensor<4>,
        pos: &[Vec<i64>],
        cond: &Tensor<2>,
        keep_prefix: bool,
    ) -> (Option<Tensor<3>>, Tensor<3>) {
        let [b, lp, _] = prefix.dims();
        let ls = suffix.dims()[1];
        let hd = self.cfg.paligemma.head_dim;
        let nhd = self.cfg.paligemma.num_heads * hd;
        let (cos, sin) = rope_tables(pos, hd, &self.device());
        let scale = (hd as f64).powf(-0.5);
        let (mut hp, mut hs) = (prefix, suffix);
        let depth = self.backbone.layers.len();
        for (i, (lb, le)) in self.backbone.layers.iter().zip(&self.expert.layers).enumerate() {
            let p = lb.qkv(&hp, None);
            let s = le.qkv(&hs, Some(cond));
            let q = apply_rope(Tensor::cat(vec![p.q, s.q], 2), &cos, &sin);
            let k = apply_rope(Tensor::cat(vec![p.k, s.k], 2), &cos, &sin);
            let v = Tensor::cat(vec![p.v, s.v], 2);
            let att = attention(q, k, v, Some(bias), scale).swap_dims(1, 2).reshape([b, lp + ls, nhd]);
            if keep_prefix || i + 1 < depth {
                let att_p = att.clone().slice([0..b, 0..lp, 0..nhd]);
                hp = lb.finish(hp, att_p, p.gate, None);
            }
            let att_s = att.slice([0..b, lp..lp + ls, 0..nhd]);
            hs = le.finish(hs, att_s, s.gate, Some(cond));
        }
        let prefix_out = keep_prefix.then(|| self.backbone.norm.forward(hp, None).0);
        (prefix_out, self.expert.norm.forward(hs, Some(cond)).0)
    }

    /// The training forward's outputs for noisy actions `x_t` at times `t`: the predicted
    /// velocity `[B, H, D]` and the prefix outputs (for mask tests).
    pub fn forward_velocity(&self, obs: &Observation, x_t: Tensor<3>, t: &[f32]) -> (Tensor<3>, Tensor<3>) {
        let (v, prefix_out) = self.velocity(obs, x_t, t, true);
        (v, prefix_out.expect("kept"))
    }

    /// `forward_velocity`, the prefix outputs only where `keep_prefix` asks for them.
    fn velocity(
        &self,
        obs: &Observation,
        x_t: Tensor<3>,
        t: &[f32],
        keep_prefix: bool,
    ) -> (Tensor<3>, Option<Tensor<3>>) {
        let prefix = self.embed_prefix(obs);
        let cond = self.time_condition(t);
        let suffix = self.action_in_proj.forward(x_t);
        let [b, h, _] = suffix.dims();
        let lp = prefix.pad[0].len();
        let mut pad = prefix.pad.clone();
        for row in pad.iter_mut() {
            row.extend(std::iter::repeat_n(true, h));
        }
        let mut ar = vec![false; lp];
        ar.push(true);
        ar.extend(std::iter::repeat_n(false, h - 1));
        let s = lp + h;
        let bias = mask_bias(&make_att_2d_masks(&pad, &ar), b, s, s, &self.device());
        let (prefix_out, suffix_out) =
            self.joint_forward(prefix.embs, suffix, &bias, &positions(&pad), &cond, keep_prefix);
        (self.action_out_proj.forward(suffix_out), prefix_out)
    }

    /// Per-element flow-matching loss `(u − v)²`, `[B, H, D]`, for given noise and times (openpi
    /// convention). RL and DPO evaluate it on fixed (t, ε) draws.
    pub fn compute_loss(&self, obs: &Observation, actions: Tensor<3>, noise: Tensor<3>, t: &[f32]) -> Tensor<3> {
        let (x_t, u) = self.noisy_actions(actions, noise, t);
        let (v, _) = self.velocity(obs, x_t, t, false);
        (u - v).square()
    }

    /// `compute_loss` and the final-normed prefix outputs `[B, L, W]` of the same forward (what a
    /// loss on the backbone's language head reads).
    pub fn compute_loss_with_prefix(
        &self,
        obs: &Observation,
        actions: Tensor<3>,
        noise: Tensor<3>,
        t: &[f32],
    ) -> (Tensor<3>, Tensor<3>) {
        let (x_t, u) = self.noisy_actions(actions, noise, t);
        let (v, prefix) = self.forward_velocity(obs, x_t, t);
        ((u - v).square(), prefix)
    }

    /// The flow-matching velocity and target on a cached prefix, for given actions, noise and
    /// times: `(v, u)` with `x_t = t·ε + (1 − t)·a`, `u = ε − a`. The same numbers as
    /// `forward_velocity` (the prefix never attends to the suffix), but one prefix serves every
    /// candidate and draw of a scene — what makes the RL and DPO surrogates affordable.
    pub fn flow_on_cache(
        &self,
        cache: &PrefixCache,
        actions: Tensor<3>,
        noise: Tensor<3>,
        t: &[f32],
    ) -> (Tensor<3>, Tensor<3>) {
        let (x_t, u) = self.noisy_actions(actions, noise, t);
        (self.denoise_step(cache, x_t, t), u)
    }

    /// The flow path at times `t` and its target (openpi): `x_t = t·ε + (1 − t)·a`, `u = ε − a`.
    fn noisy_actions(&self, actions: Tensor<3>, noise: Tensor<3>, t: &[f32]) -> (Tensor<3>, Tensor<3>) {
        let [b, _, _] = actions.dims();
        let tt = Tensor::<1>::from_data(TensorData::new(t.to_vec(), [b]), &self.device()).reshape([b, 1, 1]);
        let x_t = noise.clone() * tt.clone() + actions.clone() * (tt.neg() + 1.0);
        (x_t, noise - actions)
    }

    /// Runs the backbone over the prefix once and keeps every layer's keys and values.
    pub fn prefix_cache(&self, obs: &Observation) -> PrefixCache {
        let prefix = self.embed_prefix(obs);
        let [b, lp, _] = prefix.embs.dims();
        let hd = self.cfg.paligemma.head_dim;
        let nhd = self.cfg.paligemma.num_heads * hd;
        let bias = mask_bias(&make_att_2d_masks(&prefix.pad, &vec![false; lp]), b, lp, lp, &self.device());
        let (cos, sin) = rope_tables(&positions(&prefix.pad), hd, &self.device());
        let scale = (hd as f64).powf(-0.5);
        let mut h = prefix.embs;
        let (mut keys, mut values) = (Vec::new(), Vec::new());
        let depth = self.backbone.layers.len();
        for (i, layer) in self.backbone.layers.iter().enumerate() {
            let p = layer.qkv(&h, None);
            let k = apply_rope(p.k, &cos, &sin);
            keys.push(k.clone());
            values.push(p.v.clone());
            // The suffix reads only the layers' keys and values: the last layer's attention
            // output, projection and MLP over the prefix would never be read.
            if i + 1 < depth {
                let q = apply_rope(p.q, &cos, &sin);
                let att = attention(q, k, p.v, Some(&bias), scale).swap_dims(1, 2).reshape([b, lp, nhd]);
                h = layer.finish(h, att, p.gate, None);
            }
        }
        PrefixCache { keys, values, pad: prefix.pad, suffix: std::sync::OnceLock::new() }
    }

    /// One denoising step on the cached prefix: the velocity at `x_t`, `[B, H, D]`.
    pub fn denoise_step(&self, cache: &PrefixCache, x_t: Tensor<3>, t: &[f32]) -> Tensor<3> {
        let cond = self.time_condition(t);
        let mut h = self.action_in_proj.forward(x_t);
        let [b, hz, _] = h.dims();
        let hd = self.cfg.action_expert.head_dim;
        let nhd = self.cfg.action_expert.num_heads * hd;
        let built;
        let frame = match cache.suffix.get() {
            Some(f) if f.horizon == hz => f,
            Some(_) => {
                built = cache.suffix_frame(hz, hd, &self.device());
                &built
            }
            None => cache.suffix.get_or_init(|| cache.suffix_frame(hz, hd, &self.device())),
        };
        let (bias, cos, sin) = (&frame.bias, &frame.cos, &frame.sin);
        let scale = (hd as f64).powf(-0.5);
        for (i, layer) in self.expert.layers.iter().enumerate() {
            let s = layer.qkv(&h, Some(&cond));
            let q = apply_rope(s.q, cos, sin);
            let k = Tensor::cat(vec![cache.keys[i].clone(), apply_rope(s.k, cos, sin)], 2);
            let v = Tensor::cat(vec![cache.values[i].clone(), s.v], 2);
            let att = attention(q, k, v, Some(bias), scale).swap_dims(1, 2).reshape([b, hz, nhd]);
            h = layer.finish(h, att, s.gate, Some(&cond));
        }
        self.action_out_proj.forward(self.expert.norm.forward(h, Some(&cond)).0)
    }

    /// N Euler steps from noise (t = 1) to actions (t = 0), the prefix run once (openpi
    /// `sample_actions`).
    pub fn sample_actions(&self, obs: &Observation, noise: Tensor<3>, num_steps: usize) -> Tensor<3> {
        if self.device() == Device::flex() {
            crate::host_matmul::on_pool(|| self.sample_actions_here(obs, noise, num_steps))
        } else {
            self.sample_actions_here(obs, noise, num_steps)
        }
    }

    fn sample_actions_here(&self, obs: &Observation, noise: Tensor<3>, num_steps: usize) -> Tensor<3> {
        let cache = self.prefix_cache(obs);
        let b = obs.batch_size();
        let dt = -1.0 / num_steps as f64;
        let mut x = noise;
        for step in 0..num_steps {
            let t = (1.0 + step as f64 * dt) as f32;
            let v = self.denoise_step(&cache, x.clone(), &vec![t; b]);
            x = x + v.mul_scalar(dt);
        }
        x
    }

    /// The same sampler recomputing the prefix at every step (reference for the cache test).
    pub fn sample_actions_uncached(&self, obs: &Observation, noise: Tensor<3>, num_steps: usize) -> Tensor<3> {
        let b = obs.batch_size();
        let dt = -1.0 / num_steps as f64;
        let mut x = noise;
        for step in 0..num_steps {
            let t = (1.0 + step as f64 * dt) as f32;
            let (v, _) = self.forward_velocity(obs, x.clone(), &vec![t; b]);
            x = x + v.mul_scalar(dt);
        }
        x
    }
}
