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
        /// cpu, cuda or cuda:N.
        #[arg(long, default_value = "cpu")]
        device: pidrive_model::DeviceSpec,
        /// Also compare with these outputs (LeRobot's): one JSON line, exit 1 beyond `--tolerance`.
        #[arg(long)]
        reference: Option<PathBuf>,
        #[arg(long, default_value_t = 1e-3)]
        tolerance: f32,
    },
    /// The device check: a preset with seeded random weights on seeded inputs, run on `--device`;
    /// writes the outputs (`--write`, the committed CPU fixtures) or compares them with a fixture
    /// (`--reference`): one JSON line, exit 1 when a relative error exceeds `--tolerance`.
    DeviceCheck {
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// cpu, cuda or cuda:N.
        #[arg(long, default_value = "cpu")]
        device: pidrive_model::DeviceSpec,
        /// Write `loss` and `sampled_actions` here (safetensors).
        #[arg(long, conflicts_with = "reference")]
        write: Option<PathBuf>,
        /// Compare with these outputs.
        #[arg(long, required_unless_present = "write")]
        reference: Option<PathBuf>,
        /// Largest relative error (max |a − b| / max |b|) that passes.
        #[arg(long, default_value_t = 1e-3)]
        tolerance: f32,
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
        ModelCommand::Parity { config, weights, inputs, out, device, reference, tolerance } => {
            let dev = device.device().map_err(anyhow::Error::msg)?;
            let start = std::time::Instant::now();
            let (loss, sampled) = pidrive_model::parity::run(&config, &weights, &inputs, &dev)
                .with_context(|| format!("parity run of {}", weights.display()))?;
            let seconds = start.elapsed().as_secs_f64();
            pidrive_model::parity::save_outputs(&out, &loss, &sampled)?;
            println!("wrote {}", out.display());
            if let Some(reference) = reference {
                let label =
                    serde_json::json!({ "fixture": inputs.display().to_string(), "device": device.to_string() });
                compare(label, &host(loss)?, &host(sampled)?, &reference, tolerance, seconds)?;
            }
        }
        ModelCommand::DeviceCheck { preset, seed, device, write, reference, tolerance } => {
            device_check(&preset, seed, &device, write.as_deref(), reference.as_deref(), tolerance)?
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

fn device_check(
    preset: &str,
    seed: u64,
    spec: &pidrive_model::DeviceSpec,
    write: Option<&std::path::Path>,
    reference: Option<&std::path::Path>,
    tolerance: f32,
) -> Result<()> {
    use pidrive_model::parity::run_seeded;
    let cfg = Pi05Config::preset(preset)?;
    let device = spec.device().map_err(anyhow::Error::msg)?;
    let start = std::time::Instant::now();
    let (loss, sampled) = run_seeded(&cfg, seed, &device)?;
    let seconds = start.elapsed().as_secs_f64();
    if let Some(out) = write {
        pidrive_model::parity::save_outputs(out, &loss, &sampled)?;
        println!("wrote the {preset} seed-{seed} outputs on {spec} to {}", out.display());
        return Ok(());
    }
    let path = reference.expect("clap requires --write or --reference");
    let label = serde_json::json!({ "preset": preset, "seed": seed, "device": spec.to_string() });
    compare(label, &host(loss)?, &host(sampled)?, path, tolerance, seconds)
}

/// A tensor's values, read back to the host.
fn host(t: Tensor<3>) -> Result<Vec<f32>> {
    t.try_into_vec_as().map_err(|e| anyhow::anyhow!("{e:?}"))
}

/// Prints `label` with the relative errors of `loss` and `sampled` against the outputs in
/// `reference`; an error when either is beyond `tolerance`.
fn compare(
    mut label: serde_json::Value,
    loss: &[f32],
    sampled: &[f32],
    reference: &std::path::Path,
    tolerance: f32,
    seconds: f64,
) -> Result<()> {
    use pidrive_model::parity::max_relative_error;
    let golden = pidrive_model::weights::read_safetensors(reference)
        .with_context(|| format!("reading {}", reference.display()))?;
    let field =
        |k: &str| golden.get(k).map(|(_, v)| v).with_context(|| format!("{} has no {k:?}", reference.display()));
    let (loss_ref, sampled_ref) = (field("loss")?, field("sampled_actions")?);
    anyhow::ensure!(
        loss.len() == loss_ref.len() && sampled.len() == sampled_ref.len(),
        "{} holds outputs of another shape",
        reference.display()
    );
    let (e_loss, e_sampled) = (max_relative_error(loss, loss_ref), max_relative_error(sampled, sampled_ref));
    let pass = e_loss < tolerance && e_sampled < tolerance;
    for (k, v) in [
        ("loss_rel_err", serde_json::json!(e_loss)),
        ("sampled_rel_err", serde_json::json!(e_sampled)),
        ("tolerance", serde_json::json!(tolerance)),
        ("pass", serde_json::json!(pass)),
        ("seconds", serde_json::json!(seconds)),
    ] {
        label[k] = v;
    }
    println!("{label}");
    anyhow::ensure!(pass, "outputs differ from {} beyond {tolerance}", reference.display());
    Ok(())
}
