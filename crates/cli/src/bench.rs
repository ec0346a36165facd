//! `pidrive bench …`: timings written as JSON lines (scripts/bench-*.sh turn them into the
//! dated result files, beside the PyTorch reference measured in the same run).

use anyhow::Result;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::Distribution;
use clap::Subcommand;
use pidrive_model::prompt::{BuiltinVocab, Tokenizer, prompt_text};
use pidrive_model::{Observation, Pi05, Pi05Config, Weights};
use std::time::Instant;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Training step (forward + backward + AdamW) and full inference (image → 64×2 actions).
    Model {
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Training batch size.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Inference batch size (observations sampled in one call).
        #[arg(long, default_value_t = 1)]
        infer_batch: usize,
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        iters: usize,
        /// `full`, `lora` or `expert-only`.
        #[arg(long, default_value = "full")]
        finetune: String,
        /// Skip the training step (the full-size model on a 24 GB machine).
        #[arg(long)]
        inference_only: bool,
        /// Data-parallel replicas for the training step (`pidrive train bc`'s `data_parallel`):
        /// the batch is cut into this many shards, each replica's forward and backward runs in
        /// its own thread, the gradients are summed before the one AdamW step.
        #[arg(long, default_value_t = 1)]
        replicas: usize,
        /// Where it runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: pidrive_model::DeviceSpec,
    },
    /// `pidrive serve` end to end over loopback: p50/p99 latency and throughput at 1, 4, 16 clients.
    Serve(crate::bench_serve::ServeBenchArgs),
    /// Closed-loop throughput: routes in lockstep, route-steps/s by part (render, policy,
    /// world), and DAgger's collection with the expert's labels.
    Rollout(crate::bench_rollout::RolloutBenchArgs),
}

fn observation(cfg: &Pi05Config, b: usize, device: &Device) -> Observation {
    let s = cfg.vision.image_size;
    let vocab = BuiltinVocab::new();
    let t = vocab
        .encode_padded(&prompt_text("turn left", &[0.1, -0.2, 0.3, 0.0]), cfg.max_tokens.max(24))
        .expect("prompt fits");
    Observation {
        images: vec![Tensor::<4>::random([b, 3, s, s], Distribution::Uniform(-1.0, 1.0), device); cfg.num_images],
        image_masks: vec![vec![true; b]; cfg.num_images],
        tokens: vec![t.ids.iter().map(|i| *i % cfg.vocab_size as u32).collect(); b],
        token_mask: vec![t.mask; b],
    }
}

/// Rows `r` of an observation.
fn rows(obs: &Observation, r: std::ops::Range<usize>) -> Observation {
    Observation {
        images: obs.images.iter().map(|t| t.clone().narrow(0, r.start, r.len())).collect(),
        image_masks: obs.image_masks.iter().map(|m| m[r.clone()].to_vec()).collect(),
        tokens: obs.tokens[r.clone()].to_vec(),
        token_mask: obs.token_mask[r].to_vec(),
    }
}

/// The training step's gradients on `k` data-parallel replicas, as `bc::step_grads` computes
/// them: shards of the batch, one forked replica each (`parallel::run_replicas`), each loss weighted by its shard's
/// share, the gradient sets summed onto `device`.
fn replica_grads(
    model: &Pi05,
    obs: &Observation,
    actions: &Tensor<3>,
    noise: &Tensor<3>,
    k: usize,
    device: &Device,
    on_pool: bool,
) -> Result<GradientsParams> {
    let n = obs.batch_size();
    let jobs: Vec<_> = pidrive_train::data::shards(n, k)
        .into_iter()
        .map(|r| {
            // As `bc::step_grads` forks a replica whose losses read the action expert alone.
            let replica = model.clone().freeze_prefix_tail().fork(device);
            let (o, a, e) = (
                rows(obs, r.clone()),
                actions.clone().narrow(0, r.start, r.len()),
                noise.clone().narrow(0, r.start, r.len()),
            );
            let weight = r.len() as f64 / n as f64;
            move || {
                let loss = replica.compute_loss(&o, a, e, &vec![0.5; r.len()]).mean().mul_scalar(weight);
                Ok(GradientsParams::from_grads(loss.backward(), &replica))
            }
        })
        .collect();
    let sets = pidrive_train::parallel::run_replicas(jobs, on_pool)?;
    Ok(pidrive_train::optim::sum_grads(model, sets, device))
}

/// The `impl` a result row names: burn's backend behind the device.
fn backend_name(spec: pidrive_model::DeviceSpec) -> &'static str {
    match spec {
        pidrive_model::DeviceSpec::Cpu => "pidrive-burn-flex",
        pidrive_model::DeviceSpec::Cuda(_) => "pidrive-burn-cuda",
    }
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Serve(args) => crate::bench_serve::run(&args)?,
        BenchCommand::Rollout(args) => crate::bench_rollout::run(&args)?,
        BenchCommand::Model { preset, batch, infer_batch, iters, finetune, inference_only, replicas, device: spec } => {
            anyhow::ensure!((1..=batch).contains(&replicas), "--replicas must be between 1 and --batch");
            let cfg = Pi05Config::preset(&preset)?;
            let mode = crate::model_cmd::parse_finetune(&finetune)?;
            let mut result = serde_json::json!({ "impl": backend_name(spec), "device": spec.to_string(), "preset": preset, "finetune": finetune, "batch": batch, "infer_batch": infer_batch, "replicas": replicas, "threads": std::thread::available_parallelism().map_or(1, |n| n.get()), "machine": pidrive_eval::machine() });
            // Inference: batch `infer_batch`, the preset's steps, prefix cached.
            let plain = spec.device().map_err(anyhow::Error::msg)?;
            plain.seed(0);
            let t = Instant::now();
            let model = Pi05::new(&cfg, &Weights::random_all(0, &plain))?;
            result["init_s"] = serde_json::json!(t.elapsed().as_secs_f64());
            let obs = observation(&cfg, infer_batch, &plain);
            let noise = Tensor::<3>::random(
                [infer_batch, cfg.action_horizon, cfg.action_dim],
                Distribution::Normal(0.0, 1.0),
                &plain,
            );
            let mut times = Vec::new();
            for i in 0..=iters.max(1) {
                let t = Instant::now();
                let out = model.sample_actions(&obs, noise.clone(), cfg.num_steps);
                let _: Vec<f32> = out.try_into_vec_as()?; // force the work to finish
                if i > 0 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            result["infer_ms"] = serde_json::json!(median_ms(times));
            drop(model);
            if !inference_only {
                let device = plain.clone().autodiff();
                device.seed(1);
                let mut model = Pi05::new(&cfg, &Weights::random_all(0, &device))?.prepare_finetune(&mode, 0);
                let mut optim = AdamWConfig::new()
                    .with_beta_1(0.9)
                    .with_beta_2(0.95)
                    .with_epsilon(1e-8)
                    .with_weight_decay(1e-10)
                    .init();
                let obs = observation(&cfg, batch, &device);
                let on_cpu = matches!(spec, pidrive_model::DeviceSpec::Cpu);
                let mut times = Vec::new();
                for i in 0..=iters.max(1) {
                    let actions = Tensor::<3>::random(
                        [batch, cfg.action_horizon, cfg.action_dim],
                        Distribution::Normal(0.0, 1.0),
                        &device,
                    );
                    let noise = Tensor::<3>::random(
                        [batch, cfg.action_horizon, cfg.action_dim],
                        Distribution::Normal(0.0, 1.0),
                        &device,
                    );
                    let t = Instant::now();
                    let grads = if replicas == 1 {
                        let one = || {
                            let loss = model.compute_loss(&obs, actions, noise, &vec![0.5; batch]).mean();
                            GradientsParams::from_grads(loss.backward(), &model)
                        };
                        // As `bc::step_grads` runs one replica on the CPU: on the host pool.
                        if on_cpu { pidrive_model::host_matmul::on_pool(one) } else { one() }
                    } else {
                        replica_grads(&model, &obs, &actions, &noise, replicas, &device, on_cpu)?
                    };
                    model = optim.step(1e-4, model, grads);
                    let _: Vec<f32> = model.action_out_proj.weight.val().try_into_vec_as()?;
                    if i > 0 {
                        times.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
                let ms = median_ms(times);
                result["train_step_ms"] = serde_json::json!(ms);
                result["train_samples_per_s"] = serde_json::json!(batch as f64 / (ms / 1e3));
            }
            println!("{result}");
        }
    }
    Ok(())
}
