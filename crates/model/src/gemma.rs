//! Gemma decoder layers for both experts (openpi `gemma.py`, HF `GemmaDecoderLayer` as patched by
//! openpi). Keys under a tower: `layers.N.{input_layernorm, self_attn.{q,k,v,o}_proj,
//! post_attention_layernorm, mlp.{gate,up,down}_proj}` and `norm`; the expert's norms are
//! adaptive (`….dense`).

use crate::config::GemmaConfig;
use crate::nn::{Linear, RmsNorm, gated_residual, gelu_tanh};
use crate::weights::{Export, Vb, WeightsError};
use burn::module::Module;
use burn::prelude::*;

#[derive(Module, Debug)]
pub struct GemmaLayer {
    pub input_layernorm: RmsNorm,
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub o_proj: Linear,
    pub post_attention_layernorm: RmsNorm,
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

/// Per-layer query/key/value of one expert's tokens, heads-first: `[B, N, S, Dh]`.
pub struct Qkv {
    pub q: Tensor<4>,
    pub k: Tensor<4>,
    pub v: Tensor<4>,
    /// The adaptive norm's gate for the attention residual.
    pub gate: Option<Tensor<3>>,
}

impl GemmaLayer {
    pub fn new(vb: &Vb, cfg: &GemmaConfig, adaptive_cond: Option<usize>) -> Result<Self, WeightsError> {
        let (w, nh, nkv, dh) = (cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim);
        let norm = |name: &str| match adaptive_cond {
            Some(c) => RmsNorm::adaptive(&vb.pp(name), w, c),
            None => RmsNorm::plain(&vb.pp(name), w),
        };
        let att = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Self {
            input_layernorm: norm("input_layernorm")?,
            q_proj: Linear::new(&att.pp("q_proj"), w, nh * dh, false)?,
            k_proj: Linear::new(&att.pp("k_proj"), w, nkv * dh, false)?,
            v_proj: Linear::new(&att.pp("v_proj"), w, nkv * dh, false)?,
            o_proj: Linear::new(&att.pp("o_proj"), nh * dh, w, false)?,
            post_attention_layernorm: norm("post_attention_layernorm")?,
            gate_proj: Linear::new(&mlp.pp("gate_proj"), w, cfg.mlp_dim, false)?,
            up_proj: Linear::new(&mlp.pp("up_proj"), w, cfg.mlp_dim, false)?,
            down_proj: Linear::new(&mlp.pp("down_proj"), cfg.mlp_dim, w, false)?,
            num_heads: nh,
            num_kv_heads: nkv,
            head_dim: dh,
        })
    }

    /// The attention half before the joint attention: norm, then q/k/v. h `[B, S, W]`.
    pub fn qkv(&self, h: &Tensor<3>, cond: Option<&Tensor<2>>) -> Qkv {
        let [b, s, _] = h.dims();
        let (normed, gate) = self.input_layernorm.forward(h.clone(), cond);
        let heads = |t: Tensor<3>, n: usize| t.reshape([b, s, n, self.head_dim]).swap_dims(1, 2);
        Qkv {
            q: heads(self.q_proj.forward(normed.clone()), self.num_heads),
            k: heads(self.k_proj.forward(normed.clone()), self.num_kv_heads),
            v: heads(self.v_proj.forward(normed), self.num_kv_heads),
            gate,
        }
    }

    /// The rest after the joint attention: o_proj, gated residual, norm, GeGLU MLP, gated
    /// residual. `att` `[B, S, Nh·Dh]` are this expert's rows of the attention output.
    pub fn finish(&self, h: Tensor<3>, att: Tensor<3>, gate: Option<Tensor<3>>, cond: Option<&Tensor<2>>) -> Tensor<3> {
        let x = gated_residual(h, self.o_proj.forward(att), gate);
        let (normed, gate) = self.post_attention_layernorm.forward(x.clone(), cond);
        let mlp =
            self.down_proj.forward(gelu_tanh(self.gate_proj.forward(normed.clone())) * self.up_proj.forward(normed));
        gated_residual(x, mlp, gate)
    }

    pub fn export(&self, key: &str, out: &mut Export) {
        self.input_layernorm.export(&format!("{key}.input_layernorm"), out);
        for (name, l) in
            [("q_proj", &self.q_proj), ("k_proj", &self.k_proj), ("v_proj", &self.v_proj), ("o_proj", &self.o_proj)]
        {
            l.export(&format!("{key}.self_attn.{name}"), out);
        }
        self.post_attention_layernorm.export(&format!("{key}.post_attention_layernorm"), out);
        for (name, l) in [("gate_proj", &self.gate_proj), ("up_proj", &self.up_proj), ("down_proj", &self.down_proj)] {
            l.export(&format!("{key}.mlp.{name}"), out);
        }
    }

    /// The linear layers LoRA can adapt (attention and MLP projections).
    pub fn linears_mut(&mut self) -> [&mut Linear; 7] {
        [
            &mut self.q_proj,
            &mut self.k_proj,
            &mut self.v_proj,
            &mut self.o_proj,
            &mut self.gate_proj,
            &mut self.up_proj,
            &mut self.down_proj,
        ]
    }
}

/// One expert's stack of layers and its final norm.
#[derive(Module, Debug)]
pub struct GemmaTower {
    pub layers: Vec<GemmaLayer>,
    pub norm: RmsNorm,
}

impl GemmaTower {
    pub fn new(vb: &Vb, cfg: &GemmaConfig, adaptive_cond: Option<usize>) -> Result<Self, WeightsError> {
        Ok(Self {
            layers: (0..cfg.depth)
                .map(|i| GemmaLayer::new(&vb.pp("layers").pp(i.to_string()), cfg, adaptive_cond))
                .collect::<Result<_, _>>()?,
            norm: match adaptive_cond {
                Some(c) => RmsNorm::adaptive(&vb.pp("norm"), cfg.width, c)?,
                None => RmsNorm::plain(&vb.pp("norm"), cfg.width)?,
            },
        })
    }

    pub fn export(&self, key: &str, out: &mut Export) {
        for (i, l) in self.layers.iter().enumerate() {
            l.export(&format!("{key}.layers.{i}"), out);
        }
        self.norm.export(&format!("{key}.norm"), out);
    }
}
