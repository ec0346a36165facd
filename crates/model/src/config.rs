//! Model configuration and presets (DESIGN.md §3).
//!
//! Sizes of the real model are openpi `gemma.py` (`gemma_2b`, `gemma_300m`) and `siglip.py`
//! (`So400m/14`), as LeRobot's `PI05Pytorch` hard-codes them. The JSON form of `Pi05Config` is the
//! contract of `pidrive model parity --config` (same keys).

use serde::{Deserialize, Serialize};

/// One Gemma tower (the PaliGemma backbone or the action expert).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

/// The SigLIP vision tower.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    pub image_size: usize,
}

impl VisionConfig {
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// The whole π0.5 model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pi05Config {
    pub paligemma: GemmaConfig,
    pub action_expert: GemmaConfig,
    pub vision: VisionConfig,
    pub vocab_size: usize,
    pub action_dim: usize,
    pub action_horizon: usize,
    pub num_steps: usize,
    /// Text tokens of the prompt (openpi `max_token_len`; 200 for π0.5).
    #[serde(default = "default_max_tokens")]
    pub max_tokens: usize,
    /// Camera images per sample (π-Drive: the front camera at t0; a two-frame policy's second
    /// image is the same camera `sample::PREV_FRAME_STEPS` records earlier, `policy::frame_tensors`).
    #[serde(default = "default_num_images")]
    pub num_images: usize,
}

fn default_max_tokens() -> usize {
    48
}
fn default_num_images() -> usize {
    1
}

/// Flow-time embedding periods (openpi `posemb_sincos`: min 4e-3, max 4.0).
pub const TIME_MIN_PERIOD: f64 = 4e-3;
pub const TIME_MAX_PERIOD: f64 = 4.0;
/// RMSNorm / LayerNorm epsilon (Gemma and SigLIP).
pub const NORM_EPS: f64 = 1e-6;
/// RoPE base (Gemma).
pub const ROPE_BASE: f64 = 10_000.0;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset {name:?}; did you mean {suggestion:?}? (presets: debug, tiny, small, pi05)")]
    UnknownPreset { name: String, suggestion: &'static str },
    #[error("invalid model config: {0}")]
    Invalid(String),
}

impl Pi05Config {
    /// The published π0.5: SigLIP So400m/14 + Gemma-2B + Gemma-300M expert, with the driving
    /// action space (64 × 2).
    pub fn pi05() -> Self {
        Self {
            paligemma: GemmaConfig {
                width: 2048,
                depth: 18,
                mlp_dim: 16_384,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            action_expert: GemmaConfig {
                width: 1024,
                depth: 18,
                mlp_dim: 4096,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            vision: VisionConfig {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                patch_size: 14,
                image_size: 224,
            },
            vocab_size: 257_152,
            action_dim: 2,
            action_horizon: 64,
            num_steps: 10,
            max_tokens: 200,
            num_images: 1,
        }
    }

    /// Unit tests only: every width tiny, still 64 × 2 actions.
    pub fn debug() -> Self {
        Self {
            paligemma: GemmaConfig { width: 32, depth: 2, mlp_dim: 64, num_heads: 2, num_kv_heads: 1, head_dim: 16 },
            action_expert: GemmaConfig {
                width: 16,
                depth: 2,
                mlp_dim: 32,
                num_heads: 2,
                num_kv_heads: 1,
                head_dim: 16,
            },
            vision: VisionConfig {
                hidden_size: 16,
                intermediate_size: 32,
                num_hidden_layers: 1,
                num_attention_heads: 2,
                patch_size: 8,
                image_size: 32,
            },
            vocab_size: crate::prompt::BuiltinVocab::SIZE,
            action_dim: 2,
            action_horizon: 64,
            num_steps: 4,
            max_tokens: 16,
            num_images: 1,
        }
    }

    /// Trains on two CPU cores in minutes: 64 × 64 images in 8 × 8 patches (64 image tokens).
    pub fn tiny() -> Self {
        Self {
            paligemma: GemmaConfig { width: 128, depth: 4, mlp_dim: 512, num_heads: 8, num_kv_heads: 1, head_dim: 16 },
            action_expert: GemmaConfig {
                width: 64,
                depth: 4,
                mlp_dim: 256,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 16,
            },
            vision: VisionConfig {
                hidden_size: 128,
                intermediate_size: 512,
                num_hidden_layers: 3,
                num_attention_heads: 4,
                patch_size: 8,
                image_size: 64,
            },
            vocab_size: crate::prompt::BuiltinVocab::SIZE,
            action_dim: 2,
            action_horizon: 64,
            num_steps: 10,
            max_tokens: 24,
            num_images: 1,
        }
    }

    /// A step up: 96 × 96 images in 12 × 12 patches, widths 256/128, depth 6.
    pub fn small() -> Self {
        Self {
            paligemma: GemmaConfig { width: 256, depth: 6, mlp_dim: 1024, num_heads: 8, num_kv_heads: 1, head_dim: 32 },
            action_expert: GemmaConfig {
                width: 128,
                depth: 6,
                mlp_dim: 512,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 32,
            },
            vision: VisionConfig {
                hidden_size: 256,
                intermediate_size: 1024,
                num_hidden_layers: 4,
                num_attention_heads: 8,
                patch_size: 12,
                image_size: 96,
            },
            vocab_size: crate::prompt::BuiltinVocab::SIZE,
            action_dim: 2,
            action_horizon: 64,
            num_steps: 10,
            max_tokens: 24,
            num_images: 1,
        }
    }

    /// openpi-style registry lookup with a did-you-mean error.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "debug" => Ok(Self::debug()),
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "pi05" => Ok(Self::pi05()),
            other => {
                let names = ["debug", "tiny", "small", "pi05"];
                let suggestion = names.iter().min_by_key(|n| edit_distance(n, other)).copied().unwrap_or("tiny");
                Err(ConfigError::UnknownPreset { name: other.into(), suggestion })
            }
        }
    }

    /// The preset this config is exactly, if any (the server's metadata names it).
    pub fn preset_name(&self) -> Option<&'static str> {
        ["debug", "tiny", "small", "pi05"].into_iter().find(|n| Self::preset(n).is_ok_and(|p| &p == self))
    }

    /// Checks what the joint attention and the checkpoint layout require.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (p, e, v) = (&self.paligemma, &self.action_expert, &self.vision);
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if p.depth != e.depth {
            return bad(format!(
                "backbone depth {} != expert depth {}: the joint attention pairs their layers",
                p.depth, e.depth
            ));
        }
        if p.num_heads != e.num_heads || p.num_kv_heads != e.num_kv_heads || p.head_dim != e.head_dim {
            return bad(
                "backbone and expert must share num_heads, num_kv_heads and head_dim (one attention over both)".into(),
            );
        }
        for g in [p, e] {
            if g.num_heads % g.num_kv_heads != 0 || g.head_dim % 2 != 0 {
                return bad("num_heads must be a multiple of num_kv_heads and head_dim even (RoPE)".into());
            }
        }
        if v.image_size % v.patch_size != 0 || v.hidden_size % v.num_attention_heads != 0 {
            return bad("image_size must be a multiple of patch_size and hidden_size of the heads".into());
        }
        if e.width % 2 != 0 {
            return bad("expert width must be even (sin/cos time embedding)".into());
        }
        if self.action_dim == 0 || self.action_horizon == 0 || self.num_steps == 0 {
            return bad("action_dim, action_horizon and num_steps must be positive".into());
        }
        Ok(())
    }

    /// Parameters by group, as the checkpoint stores them, without the unused expert `lm_head`.
    pub fn param_counts(&self) -> ParamCounts {
        let v = &self.vision;
        let (c, i) = (v.hidden_size, v.intermediate_size);
        let vision = 3 * v.patch_size * v.patch_size * c
            + c
            + v.num_patches() * c
            + v.num_hidden_layers * (4 * (c * c + c) + 2 * 2 * c + (c * i + i) + (i * c + c))
            + 2 * c;
        let projector = c * self.paligemma.width + self.paligemma.width;
        let gemma_layer = |g: &GemmaConfig, norms: usize| {
            let q = g.width * g.num_heads * g.head_dim;
            let kv = 2 * g.width * g.num_kv_heads * g.head_dim;
            let o = g.num_heads * g.head_dim * g.width;
            q + kv + o + 3 * g.width * g.mlp_dim + norms
        };
        let p = &self.paligemma;
        let backbone = p.depth * gemma_layer(p, 2 * p.width) + p.width;
        let embedding = self.vocab_size * p.width;
        let e = &self.action_expert;
        let ada = e.width * 3 * e.width + 3 * e.width;
        let expert = e.depth * gemma_layer(e, 2 * ada) + ada;
        let projections =
            2 * (self.action_dim * e.width + e.width) - e.width + self.action_dim + 2 * (e.width * e.width + e.width);
        ParamCounts { vision, projector, embedding, backbone, expert, projections }
    }
}

/// Parameter counts per group (see `Pi05Config::param_counts`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ParamCounts {
    pub vision: usize,
    pub projector: usize,
    pub embedding: usize,
    pub backbone: usize,
    pub expert: usize,
    /// action in/out projections and the time MLP.
    pub projections: usize,
}

impl ParamCounts {
    pub fn total(&self) -> usize {
        self.vision + self.projector + self.embedding + self.backbone + self.expert + self.projections
    }
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for j in 0..b.len() {
            let tmp = row[j + 1];
            row[j + 1] = (prev + (ca != b[j]) as usize).min(row[j] + 1).min(row[j + 1] + 1);
            prev = tmp;
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pi05_has_3_35_billion_parameters() {
        // LeRobot's pi05_base holds 3,616,757,520 F32 parameters with the unused expert lm_head
        // (257,152 × 1,024 = 263,323,648) and 32-dim action projections.
        let mut cfg = Pi05Config::pi05();
        cfg.action_dim = 32;
        let with_lm_head = cfg.param_counts().total() + 257_152 * 1024;
        assert_eq!(with_lm_head, 3_616_757_520);
        let driving = Pi05Config::pi05().param_counts().total();
        assert!((driving as f64 - 3.35e9).abs() / 3.35e9 < 0.01, "{driving}");
    }

    #[test]
    fn presets_validate_and_unknown_names_suggest() {
        for name in ["debug", "tiny", "small", "pi05"] {
            Pi05Config::preset(name).unwrap().validate().unwrap();
        }
        let err = Pi05Config::preset("tinny").unwrap_err().to_string();
        assert!(err.contains("\"tiny\""), "{err}");
    }
}
