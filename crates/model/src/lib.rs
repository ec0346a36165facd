//! π0.5 on burn (SPEC §3): `config` (presets), `vision` (SigLIP), `gemma` (decoder layers),
//! `pi05` (the joint model: embed_prefix, compute_loss, prefix_cache, denoise_step,
//! sample_actions), `nn` (blocks), `kernels` (vectorised host softmax and GELU for inference), `weights` (LeRobot checkpoint layout), `prompt` (tokenizers).
pub mod config;
pub mod device;
pub mod finetune;
pub mod gemma;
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
