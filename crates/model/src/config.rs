//! Model configuration and presets (SPEC §3).
//!
//! Sizes of the real model come from openpi `gemma.py` (`gemma_2b`, `gemma_300m`) and
//! `siglip.py` (`So400m/14`), as LeRobot's `PI05Pytorch` hard-codes them.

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
}

impl Pi05Config {
    /// The published π0.5: SigLIP So400m/14 + Gemma-2B + Gemma-300M expert.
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
        }
    }
}
