//! Building blocks, each exactly as the PyTorch reference computes it.
//!
//! Shapes legend (used across the model): B batch, S sequence, L prefix length, H action
//! horizon, D model width, Nh heads, Nkv key/value heads, Dh head dim.

use crate::weights::{Export, Init, Vb, WeightsError};
use burn::module::{Module, Param};
use burn::prelude::*;

/// Low-rank adapter of a linear layer: y += (x·A)·B·(α/r), A `[in, r]`, B `[r, out]` (B starts at
/// zero, so an adapted model starts equal to its base).
#[derive(Module, Debug)]
pub struct Lora {
    pub a: Param<Tensor<2>>,
    pub b: Param<Tensor<2>>,
    pub scale: f64,
}

/// A linear layer with the weight stored `[in, out]` (the checkpoint's `[out, in]` transposed).
#[derive(Module, Debug)]
pub struct Linear {
    pub weight: Param<Tensor<2>>,
    pub bias: Option<Param<Tensor<1>>>,
    pub lora: Option<Lora>,
}

impl Linear {
    pub fn new(vb: &Vb, d_in: usize, d_out: usize, bias: bool) -> Result<Self, WeightsError> {
        Ok(Self {
            weight: vb.linear_weight("weight", d_in, d_out, Init::FanIn(d_in))?,
            bias: if bias { Some(vb.param("bias", [d_out], Init::FanIn(d_in))?) } else { None },
            lora: None,
        })
    }

    /// `x · W (+ b)` over the last dimension, any rank.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let dims = x.dims();
        let d_in = dims[D - 1];
        let rows: usize = dims[..D - 1].iter().product();
        let flat: Tensor<2> = x.reshape([rows, d_in]);
        let mut y = crate::kernels::matmul(flat.clone(), self.weight.val());
        if let Some(lora) = &self.lora {
            y = y + flat.matmul(lora.a.val()).matmul(lora.b.val()).mul_scalar(lora.scale);
        }
        if let Some(b) = &self.bias {
            y = y + b.val().unsqueeze_dim::<2>(0);
        }
        let d_out = self.weight.dims()[1];
        let mut out_dims = dims;
        out_dims[D - 1] = d_out;
        y.reshape(out_dims)
    }

    /// Adds a LoRA adapter of rank `r` with A = `a_init` and B = 0. `key` names the adapted layer
    /// (its parameter ids derive from it, so optimiser state survives a save and reload).
    pub fn add_lora(&mut self, key: &str, rank: usize, alpha: f64, a_init: Vec<f32>, device: &Device) {
        let [d_in, d_out] = self.weight.dims();
        let a = Tensor::<2>::from_data(TensorData::new(a_init, [d_in, rank]), device);
        let b = Tensor::<2>::zeros([rank, d_out], device);
        let (mut a, mut b) = (Param::from_tensor(a), Param::from_tensor(b));
        a.id = crate::weights::param_id(&format!("{key}.lora_A"));
        b.id = crate::weights::param_id(&format!("{key}.lora_B"));
        self.lora = Some(Lora { a, b, scale: alpha / rank as f64 });
    }

    /// The effective weight `[in, out]` with any adapter merged.
    pub fn merged_weight(&self) -> Tensor<2> {
        match &self.lora {
            Some(l) => self.weight.val() + l.a.val().matmul(l.b.val()).mul_scalar(l.scale),
            None => self.weight.val(),
        }
    }

    /// Saves in checkpoint layout (`[out, in]`), LoRA merged into the weight.
    pub fn export(&self, key: &str, out: &mut Export) {
        out.put(format!("{key}.weight"), &self.merged_weight().transpose());
        if let Some(b) = &self.bias {
            out.put(format!("{key}.bias"), &b.val());
        }
    }
}

/// SigLIP's LayerNorm: `(x − mean)/sqrt(var + eps)·w + b`, biased variance, eps 1e-6.
#[derive(Module, Debug)]
pub struct LayerNorm {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(vb: &Vb, d: usize) -> Result<Self, WeightsError> {
        Ok(Self {
            weight: vb.param("weight", [d], Init::Ones)?,
            bias: vb.param("bias", [d], Init::Zeros)?,
            eps: crate::config::NORM_EPS,
        })
    }

    /// `(x − mean)·rsqrt(var + eps)·weight + bias` over the last dimension (`kernels::layer_norm`).
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        crate::kernels::layer_norm(x, &self.weight.val(), &self.bias.val(), self.eps)
    }

    pub fn export(&self, key: &str, out: &mut Export) {
        out.put(format!("{key}.weight"), &self.weight.val());
        out.put(format!("{key}.bias"), &self.bias.val());
    }
}

/// Broadcasts a `[d]` vector against a rank-`D` tensor over its last dimension.
pub fn expand_last<const D: usize>(v: Tensor<1>) -> Tensor<D> {
    let d = v.dims()[0];
    let mut shape = [1usize; D];
    shape[D - 1] = d;
    v.reshape(shape)
}

/// Gemma's RMSNorm, plain (`·(1 + w)`, the backbone) or adaptive (the expert: a dense layer of
/// the flow-time condition gives scale, shift and gate; `·(1 + scale) + shift`, and the gate
/// multiplies the residual branch). Key layout: `weight` or `dense.{weight,bias}`.
#[derive(Module, Debug)]
pub struct RmsNorm {
    pub weight: Option<Param<Tensor<1>>>,
    pub dense: Option<Linear>,
    pub eps: f64,
}

impl RmsNorm {
    pub fn plain(vb: &Vb, d: usize) -> Result<Self, WeightsError> {
        Ok(Self { weight: Some(vb.param("weight", [d], Init::Zeros)?), dense: None, eps: crate::config::NORM_EPS })
    }

    /// Adaptive: `dense` maps the condition (width `cond_dim`) to 3·d; zero-initialised as LeRobot.
    pub fn adaptive(vb: &Vb, d: usize, cond_dim: usize) -> Result<Self, WeightsError> {
        let vb = vb.pp("dense");
        let dense = Linear {
            weight: vb.linear_weight("weight", cond_dim, 3 * d, Init::Zeros)?,
            bias: Some(vb.param("bias", [3 * d], Init::Zeros)?),
            lora: None,
        };
        Ok(Self { weight: None, dense: Some(dense), eps: crate::config::NORM_EPS })
    }

    /// Returns the normalised input and, when adaptive, the gate `[B, 1, d]`.
    /// `cond` is `[B, cond_dim]`.
    pub fn forward(&self, x: Tensor<3>, cond: Option<&Tensor<2>>) -> (Tensor<3>, Option<Tensor<3>>) {
        match (&self.dense, cond) {
            (Some(dense), Some(cond)) => {
                let m = dense.forward(cond.clone()).unsqueeze_dim::<3>(1); // [B, 1, 3d]
                let mut parts = m.chunk(3, 2);
                let gate = parts.pop().unwrap();
                let shift = parts.pop().unwrap();
                let scale = parts.pop().unwrap();
                (crate::kernels::rms_modulate(x, self.eps, &scale, Some(&shift)), Some(gate))
            }
            _ => {
                let w = expand_last::<3>(self.weight.as_ref().expect("plain RMSNorm has a weight").val());
                (crate::kernels::rms_modulate(x, self.eps, &w, None), None)
            }
        }
    }

    pub fn export(&self, key: &str, out: &mut Export) {
        match (&self.weight, &self.dense) {
            (Some(w), _) => out.put(format!("{key}.weight"), &w.val()),
            (None, Some(d)) => d.export(&format!("{key}.dense"), out),
            _ => unreachable!("an RMSNorm is plain or adaptive"),
        }
    }
}

/// `x + y·gate` (or `x + y` without a gate): openpi's `_gated_residual`.
pub fn gated_residual(x: Tensor<3>, y: Tensor<3>, gate: Option<Tensor<3>>) -> Tensor<3> {
    match gate {
        Some(g) => x + y * g,
        None => x + y,
    }
}

/// PyTorch's `gelu(approximate="tanh")`, 0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³))), written
/// as the identical x·σ(2·√(2/π)·(x + 0.044715·x³)) = x / (1 + exp(−2z)): one `exp` instead of
/// burn's `powf(3)` + `tanh` (scalar libm calls that were 40% of CPU inference time); on the
/// inference device one vectorised pass (`kernels::gelu_tanh`).
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    crate::kernels::gelu_tanh(x)
}

/// RoPE tables (HF `GemmaRotaryEmbedding`): for integer positions `[B, S]`, `cos` and `sin` of
/// `pos · base^(−2i/Dh)` repeated over both halves, each `[B, 1, S, Dh]`.
pub fn rope_tables(positions: &[Vec<i64>], head_dim: usize, device: &Device) -> (Tensor<4>, Tensor<4>) {
    let (b, s) = (positions.len(), positions[0].len());
    let half = head_dim / 2;
    let inv_freq: Vec<f32> =
        (0..half).map(|i| 1.0 / (crate::config::ROPE_BASE as f32).powf(2.0 * i as f32 / head_dim as f32)).collect();
    let mut cos = Vec::with_capacity(b * s * head_dim);
    let mut sin = Vec::with_capacity(b * s * head_dim);
    for row in positions {
        for &p in row {
            for _half in 0..2 {
                for f in &inv_freq {
                    // f32 product as `inv_freq.float() @ position_ids.float()` in the reference.
                    let angle = *f * p as f32;
                    cos.push(angle.cos());
                    sin.push(angle.sin());
                }
            }
        }
    }
    let cos = Tensor::<4>::from_data(TensorData::new(cos, [b, 1, s, head_dim]), device);
    let sin = Tensor::<4>::from_data(TensorData::new(sin, [b, 1, s, head_dim]), device);
    (cos, sin)
}

/// `x·cos + rotate_half(x)·sin`, `x` `[B, N, S, Dh]` (one pass on the inference device,
/// `kernels::rope`).
pub fn apply_rope(x: Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
    crate::kernels::rope(x, cos, sin)
}

/// The additive mask value of openpi (`OPENPI_ATTENTION_MASK_VALUE`); finite, so a fully masked
/// (padding) row softmaxes to a uniform row instead of NaN.
pub const MASK_VALUE: f32 = -2.381_976_4e38;

/// Scaled dot-product attention with an additive bias, softmax in f32 (HF `eager_attention_forward`).
/// q `[B, Nh, Sq, Dh]`, k/v `[B, Nkv, Sk, Dh]`, bias `[B, 1, Sq, Sk]` (absent: every key is
/// visible). On the Flex device, with or without autodiff, this is the fused host attention
/// (`host_attention`).
/// Elsewhere grouped-query attention runs without repeating k and v: the `Nh/Nkv` query heads
/// of a group are stacked into one `[rep·Sq, Dh]` matrix per kv head (a view, heads of a group
/// being adjacent), so each group is one matmul against its shared keys and values.
pub fn attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, bias: Option<&Tensor<4>>, scale: f64) -> Tensor<4> {
    if let Some(out) = crate::host_attention::attention(&q, &k, &v, bias, scale as f32)
        .or_else(|| crate::host_attention::ad::attention(&q, &k, &v, bias, scale as f32))
    {
        return out;
    }
    let [b, nh, sq, dh] = q.dims();
    let [_, nkv, sk, _] = k.dims();
    let rep = nh / nkv;
    // burn's fused `module::attention` measured slower here (64 vs 56 ms tiny inference).
    let scores = q.reshape([b, nkv, rep * sq, dh]).matmul(k.swap_dims(2, 3)).reshape([b, nh, sq, sk]);
    let probs = match bias {
        Some(bias) => crate::kernels::attention_probs(scores, bias, scale),
        None => crate::kernels::softmax_last(scores.mul_scalar(scale)),
    };
    probs.reshape([b, nkv, rep * sq, sk]).matmul(v).reshape([b, nh, sq, dh])
}

/// Additive bias `[B, 1, Sq, Sk]` from a boolean "may attend" matrix (row-major `[B][Sq][Sk]`).
pub fn mask_bias(allowed: &[bool], b: usize, sq: usize, sk: usize, device: &Device) -> Tensor<4> {
    let values: Vec<f32> = allowed.iter().map(|a| if *a { 0.0 } else { MASK_VALUE }).collect();
    Tensor::<4>::from_data(TensorData::new(values, [b, 1, sq, sk]), device)
}
