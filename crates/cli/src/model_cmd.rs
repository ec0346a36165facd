//! `pidrive model …`: the parity contract and the presets' parameter counts.

use anyhow::{Context, Result};
use burn::prelude::*;
use clap::Subcommand;
use pidrive_model::finetune::{Finetune, param_table};
use pidrive_model::{Pi05, Pi05Config, Weights};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum ModelCommand {
    /// Run a LeRobot PI05 fixture: training loss for the given noise/time and sampled actions.
    Parity {
        /// `{"paligemma": {...}, "action_expert": {...}, "vision": {...}, "vocab_size", "action_dim", "action_horizon", "num_steps"}`
        #[arg(long)]
        config: PathBuf,
        /// A LeRobot `PI05Pytorch` state dict (safetensors).
        #[arg(long)]
        weights: PathBuf,
        /// `image0..`, `img_mask0..`, `tokens`, `lang_mask`, `actions`, `noise`, `time`.
        #[arg(long)]
        inputs: PathBuf,
        /// Writes `loss` and `sampled_actions`.
        #[arg(long)]
        out: PathBuf,
    },
    /// Save an untrained policy (random weights, the training-start init, and nominal norm stats)
    /// as a checkpoint `pidrive serve` and `pidrive eval` load: for tests and benchmarks.
    Init {
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print a preset's configuration (JSON, the parity contract's format) and parameter counts.
    Info {
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// `full`, `lora` (rank 32, α 64 as the paper) or `expert-only`.
        #[arg(long, default_value = "lora")]
        finetune: String,
        /// Only print the config JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn parse_finetune(s: &str) -> Result<Finetune> {
    Ok(match s {
        "full" => Finetune::Full,
        "lora" => Finetune::paper(),
        "expert-only" | "expert_only" => Finetune::ExpertOnly,
        other => anyhow::bail!("unknown --finetune {other:?} (full, lora, expert-only)"),
    })
}

pub fn run(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::Parity { config, weights, inputs, out } => {
            pidrive_model::parity::run_to_file(&config, &weights, &inputs, &out, &Device::flex())
                .with_context(|| format!("parity run of {}", weights.display()))?;
            println!("wrote {}", out.display());
        }
        ModelCommand::Init { preset, out, seed } => {
            let cfg = Pi05Config::preset(&preset)?;
            let model = Pi05::new(&cfg, &Weights::random(seed, &Device::flex()))?;
            pidrive_model::policy::save_policy(&out, &model, &pidrive_model::policy::ModelNorm::nominal())?;
            println!("wrote an untrained {preset} policy (random weights, seed {seed}) to {}", out.display());
        }
        ModelCommand::Info { preset, finetune, json } => {
            let cfg = Pi05Config::preset(&preset)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&cfg)?);
                return Ok(());
            }
            let mode = parse_finetune(&finetune)?;
            println!("preset {preset}:\n{}\n", serde_json::to_string_pretty(&cfg)?);
            let counts = cfg.param_counts();
            println!("parameters (computed from the config): {counts:?}, total {}", counts.total());
            if counts.total() < 50_000_000 {
                // Small enough to build: count the real module tree, with LoRA adapters.
                let model = Pi05::new(&cfg, &Weights::random(0, &Device::flex()))?.prepare_finetune(&mode, 0);
                println!("\n{}", param_table(&model.param_groups(), &mode));
            }
        }
    }
    Ok(())
}
