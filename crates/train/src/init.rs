//! Model initialisation for training: a seeded random π0.5 (with number-coded state tokens) or a
//! pretrained checkpoint with re-initialised action projections, prepared for fine-tuning.

use crate::config::TrainConfig;
use anyhow::{Context, Result};
use burn::prelude::*;
use pidrive_model::prompt::BuiltinVocab;
use pidrive_model::{Pi05, Weights};

/// The model a run starts from: random (structural init: zero adaRMS gates, as LeRobot), or a
/// pretrained π0.5 checkpoint whose action projections are re-initialised for our action space.
pub fn initial_model(cfg: &TrainConfig, device: &Device) -> Result<Pi05> {
    let mcfg = cfg.model_config();
    let model = match &cfg.init_checkpoint {
        // From scratch the state-bin tokens start from a smooth code of their value (a
        // pretrained Gemma reads numbers; random rows would not); see `BuiltinVocab::number_code`.
        None => {
            let model = Pi05::new(&mcfg, &Weights::random(cfg.seed, device))?;
            match cfg.state_token_init.as_str() {
                "number" => model.with_token_rows(
                    BuiltinVocab::FIRST_BIN as usize,
                    &BuiltinVocab::number_code(mcfg.paligemma.width),
                ),
                _ => model,
            }
        }
        Some(path) => {
            let mut map = pidrive_model::weights::read_safetensors(path)
                .with_context(|| format!("init checkpoint {}", path.display()))?;
            let dropped: Vec<String> = map
                .keys()
                .filter(|k| k.starts_with("action_in_proj.") || k.starts_with("action_out_proj."))
                .cloned()
                .collect();
            for k in &dropped {
                map.remove(k);
            }
            Pi05::new_reinit(&mcfg, map, &["action_in_proj.", "action_out_proj."], cfg.seed, device)?
        }
    };
    let mut model = model.prepare_finetune(&cfg.finetune_mode().map_err(anyhow::Error::msg)?, cfg.seed);
    if cfg.freeze_vision {
        model.vision = model.vision.no_grad();
    }
    Ok(model)
}
