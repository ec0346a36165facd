//! SigLIP vision tower (HF `SiglipVisionTransformer`, as PaliGemma uses it: no pooling head).
//! Keys under `…vision_tower.vision_model`: `embeddings.{patch_embedding,position_embedding}`,
//! `encoder.layers.N.{layer_norm1,self_attn.{q,k,v,out}_proj,layer_norm2,mlp.{fc1,fc2}}`,
//! `post_layernorm`.

use crate::config::VisionConfig;
use crate::nn::{LayerNorm, Linear, gelu_tanh};
use crate::weights::{Export, Init, Vb, WeightsError};
use burn::module::{Module, Param};
use burn::prelude::*;

#[derive(Module, Debug)]
pub struct SiglipLayer {
    pub layer_norm1: LayerNorm,
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub out_proj: Linear,
    pub layer_norm2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub num_heads: usize,
}

impl SiglipLayer {
    fn new(vb: &Vb, cfg: &VisionConfig) -> Result<Self, WeightsError> {
        let (c, i) = (cfg.hidden_size, cfg.intermediate_size);
        let att = vb.pp("self_attn");
        Ok(Self {
            layer_norm1: LayerNorm::new(&vb.pp("layer_norm1"), c)?,
            q_proj: Linear::new(&att.pp("q_proj"), c, c, true)?,
            k_proj: Linear::new(&att.pp("k_proj"), c, c, true)?,
            v_proj: Linear::new(&att.pp("v_proj"), c, c, true)?,
            out_proj: Linear::new(&att.pp("out_proj"), c, c, true)?,
            layer_norm2: LayerNorm::new(&vb.pp("layer_norm2"), c)?,
            fc1: Linear::new(&vb.pp("mlp").pp("fc1"), c, i, true)?,
            fc2: Linear::new(&vb.pp("mlp").pp("fc2"), i, c, true)?,
            num_heads: cfg.num_attention_heads,
        })
    }

    /// x `[B, N, C]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, n, c] = x.dims();
        let (nh, dh) = (self.num_heads, c / self.num_heads);
        let h = self.layer_norm1.forward(x.clone());
        let split = |t: Tensor<3>| t.reshape([b, n, nh, dh]).swap_dims(1, 2); // [B, Nh, N, Dh]
        let (q, k, v) = (
            split(self.q_proj.forward(h.clone())),
            split(self.k_proj.forward(h.clone())),
            split(self.v_proj.forward(h)),
        );
        let att = crate::nn::attention(q, k, v, None, (dh as f64).powf(-0.5)).swap_dims(1, 2).reshape([b, n, c]);
        let x = x + self.out_proj.forward(att);
        let h = self.fc2.forward(gelu_tanh(self.fc1.forward(self.layer_norm2.forward(x.clone()))));
        x + h
    }

    fn export(&self, key: &str, out: &mut Export) {
        self.layer_norm1.export(&format!("{key}.layer_norm1"), out);
        for (name, l) in
            [("q_proj", &self.q_proj), ("k_proj", &self.k_proj), ("v_proj", &self.v_proj), ("out_proj", &self.out_proj)]
        {
            l.export(&format!("{key}.self_attn.{name}"), out);
        }
        self.layer_norm2.export(&format!("{key}.layer_norm2"), out);
        self.fc1.export(&format!("{key}.mlp.fc1"), out);
        self.fc2.export(&format!("{key}.mlp.fc2"), out);
    }
}

#[derive(Module, Debug)]
pub struct SiglipVision {
    /// Conv weight `[C, 3, p, p]` applied as a patch matmul (kernel = stride = p, no padding).
    pub patch_weight: Param<Tensor<4>>,
    pub patch_bias: Param<Tensor<1>>,
    pub position_embedding: Param<Tensor<2>>,
    pub layers: Vec<SiglipLayer>,
    pub post_layernorm: LayerNorm,
    pub patch_size: usize,
}

impl SiglipVision {
    pub fn new(vb: &Vb, cfg: &VisionConfig) -> Result<Self, WeightsError> {
        let (c, p) = (cfg.hidden_size, cfg.patch_size);
        let emb = vb.pp("embeddings");
        Ok(Self {
            patch_weight: emb.pp("patch_embedding").param("weight", [c, 3, p, p], Init::FanIn(3 * p * p))?,
            patch_bias: emb.pp("patch_embedding").param("bias", [c], Init::Zeros)?,
            position_embedding: emb.pp("position_embedding").param(
                "weight",
                [cfg.num_patches(), c],
                Init::Normal(0.02),
            )?,
            layers: (0..cfg.num_hidden_layers)
                .map(|i| SiglipLayer::new(&vb.pp("encoder.layers").pp(i.to_string()), cfg))
                .collect::<Result<_, _>>()?,
            post_layernorm: LayerNorm::new(&vb.pp("post_layernorm"), c)?,
            patch_size: p,
        })
    }

    /// Images `[B, 3, H, W]` in [−1, 1] → tokens `[B, N, C]`.
    pub fn forward(&self, images: Tensor<4>) -> Tensor<3> {
        let mut x = self.embed(images);
        for layer in &self.layers {
            x = layer.forward(x);
        }
        self.post_layernorm.forward(x)
    }

    /// The encoder's input: patch embedding plus position embedding, `[B, N, C]`.
    pub fn embed(&self, images: Tensor<4>) -> Tensor<3> {
        let [b, ch, h, w] = images.dims();
        let p = self.patch_size;
        let (hp, wp) = (h / p, w / p);
        let c = self.patch_bias.dims()[0];
        // [B, 3, Hp, p, Wp, p] → [B, Hp, Wp, 3, p, p] → [B·N, 3p²]: the conv's (in, kh, kw) order.
        let patches: Tensor<6> = images.reshape([b, ch, hp, p, wp, p]);
        let patches = patches.permute([0, 2, 4, 1, 3, 5]).reshape([b * hp * wp, ch * p * p]);
        let weight = self.patch_weight.val().reshape([c, ch * p * p]).transpose();
        let emb = patches.matmul(weight) + self.patch_bias.val().unsqueeze_dim::<2>(0);
        emb.reshape([b, hp * wp, c]) + self.position_embedding.val().unsqueeze_dim::<3>(0)
    }

    pub fn export(&self, key: &str, out: &mut Export) {
        out.put(format!("{key}.embeddings.patch_embedding.weight"), &self.patch_weight.val());
        out.put(format!("{key}.embeddings.patch_embedding.bias"), &self.patch_bias.val());
        out.put(format!("{key}.embeddings.position_embedding.weight"), &self.position_embedding.val());
        for (i, l) in self.layers.iter().enumerate() {
            l.export(&format!("{key}.encoder.layers.{i}"), out);
        }
        self.post_layernorm.export(&format!("{key}.post_layernorm"), out);
    }
}
