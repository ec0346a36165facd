//! π0.5 on burn (DESIGN.md §3): `config` (presets), `device` (`DeviceSpec`: which backend),
//! `vision` (SigLIP), `gemma` (decoder layers), `pi05` (the joint model: embed_prefix,
//! compute_loss, prefix_cache, denoise_step, sample_actions), `nn` (blocks), `kernels` (host
//! kernels: masked softmax, softmax, tanh-GELU, RMSNorm with modulation, RoPE; softmax and GELU as fused
//! autodiff ops), `host_matmul` (the Flex device's blocked matmuls, autodiff included), `host_attention` (its
//! fused attention, forward and backward), `weights` (the LeRobot checkpoint
//! layout), `finetune` (LoRA and parameter groups), `prompt` (tokenizers), `policy` (the
//! physical-units policy every consumer calls), `parity` (the PyTorch parity contract).
pub mod config;
pub mod device;
pub mod finetune;
pub mod gemma;
pub mod host_attention;
pub mod host_matmul;
pub mod kernels;
pub mod nn;
pub mod parity;
pub mod pi05;
pub mod policy;
pub mod prompt;
pub mod vision;
pub mod weights;

pub use config::{GemmaConfig, Pi05Config, VisionConfig};
pub use device::DeviceSpec;
pub use pi05::{Observation, Pi05};
pub use weights::Weights;
