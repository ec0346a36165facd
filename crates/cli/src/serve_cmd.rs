//! `pidrive serve`: loads a policy and serves it over openpi's websocket protocol.

use anyhow::{Context, Result};
use clap::Args;
use pidrive_model::policy::{ModelNorm, Policy, load_policy};
use pidrive_model::{Pi05, Pi05Config, Weights};
use pidrive_serve::{BatchConfig, PolicyEngine, ServeConfig};
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args, Clone, Debug)]
pub struct ModelSource {
    /// A checkpoint directory, or a run directory (its `best/`, else `latest`).
    #[arg(long, required_unless_present = "random_init", conflicts_with = "random_init")]
    pub checkpoint: Option<PathBuf>,
    /// Serve an untrained model of this preset (random weights, nominal norm stats): benchmarks only.
    #[arg(long)]
    pub random_init: Option<String>,
    /// Sampling temperature (as `pidrive eval --noise-scale`): 1 samples the model's own
    /// distribution, 0 answers every observation with one deterministic chunk.
    #[arg(long, default_value_t = 1.0)]
    pub noise_scale: f32,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: pidrive_model::DeviceSpec,
}

impl ModelSource {
    pub fn engine(&self) -> Result<PolicyEngine> {
        let device = self.device.device().map_err(anyhow::Error::msg)?;
        if let Some(path) = &self.checkpoint {
            let mut policy = load_policy(path, &device).with_context(|| format!("loading {}", path.display()))?;
            policy.noise_scale = crate::eval_cmd::noise_scale(self.noise_scale)?;
            let checkpoint = Some(policy.dir.display().to_string());
            return Ok(PolicyEngine { policy, device, checkpoint });
        }
        let preset = self.random_init.as_deref().expect("clap requires one of the two");
        let cfg = Pi05Config::preset(preset)?;
        let model = Pi05::new(&cfg, &Weights::random_all(0, &device))?;
        let mut policy = Policy::new(model, ModelNorm::nominal(), PathBuf::new());
        policy.noise_scale = crate::eval_cmd::noise_scale(self.noise_scale)?;
        Ok(PolicyEngine { policy, device, checkpoint: None })
    }
}

#[derive(Args, Clone, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelSource,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// 0 picks a free port (the chosen address is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Require `Authorization: Api-Key KEY` (default: the PIDRIVE_API_KEY environment variable, if set).
    #[arg(long)]
    pub api_key: Option<String>,
    #[command(flatten)]
    pub limits: LimitArgs,
}

#[derive(Args, Clone, Debug)]
pub struct LimitArgs {
    /// Most requests in one model call.
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    /// How long the worker waits for more requests to fill a batch (0: only those already queued).
    #[arg(long, default_value_t = 0.0)]
    pub batch_wait_ms: f64,
    /// Requests waiting for the model; when full, a request gets a `server busy` error frame.
    #[arg(long, default_value_t = 32)]
    pub queue: usize,
    /// Concurrent websocket clients; more are refused with HTTP 503.
    #[arg(long, default_value_t = 64)]
    pub max_clients: usize,
    /// Largest request message, MiB (bigger ones get an error frame and a close).
    #[arg(long, default_value_t = 32.0)]
    pub max_message_mb: f64,
    /// Seconds a client may stay silent between requests before it is closed (its slot freed).
    #[arg(long, default_value_t = 60.0)]
    pub idle_timeout_s: f64,
}

impl LimitArgs {
    pub fn config(&self, api_key: Option<String>, log: bool) -> Result<ServeConfig> {
        use pidrive_core::range::{Range, check_count};
        check_count("--max-batch", self.max_batch, 1, 4096)
            .and_then(|_| check_count("--queue", self.queue, 1, 1 << 20))
            .and_then(|_| check_count("--max-clients", self.max_clients, 1, 1 << 16))
            .and_then(|_| Range::closed(0.0, 10_000.0).check("--batch-wait-ms", self.batch_wait_ms))
            .and_then(|_| {
                Range { lo: 0.0, lo_open: true, hi: 4096.0, hi_open: false }
                    .check("--max-message-mb", self.max_message_mb)
            })
            .and_then(|_| {
                Range { lo: 0.0, lo_open: true, hi: 86_400.0, hi_open: false }
                    .check("--idle-timeout-s", self.idle_timeout_s)
            })
            .map_err(anyhow::Error::msg)?;
        Ok(ServeConfig {
            api_key,
            max_message_bytes: (self.max_message_mb * (1 << 20) as f64) as usize,
            max_clients: self.max_clients,
            queue_capacity: self.queue,
            batch: BatchConfig {
                max_batch: self.max_batch,
                batch_wait: Duration::from_secs_f64(self.batch_wait_ms / 1e3),
            },
            idle_timeout: Duration::from_secs_f64(self.idle_timeout_s),
            log,
        })
    }
}

pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?)
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let api_key = args.api_key.clone().or_else(|| std::env::var("PIDRIVE_API_KEY").ok().filter(|k| !k.is_empty()));
    let cfg = args.limits.config(api_key, true)?;
    let engine = args.model.engine()?;
    let info = pidrive_serve::Engine::info(&engine);
    pidrive_serve::log_panics_briefly();
    let rt = runtime()?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind((args.host.as_str(), args.port))
            .await
            .with_context(|| format!("binding {}:{}", args.host, args.port))?;
        let addr = listener.local_addr()?;
        println!(
            "pidrive serve: listening on ws://{addr} (preset {}, {} px, norm stats {}, {}); GET /healthz",
            info.preset,
            info.image_size,
            info.norm_stats_id,
            if cfg.api_key.is_some() { "API key required" } else { "no API key" }
        );
        std::io::stdout().flush()?;
        // Ctrl-C or SIGTERM (a container stop): stop accepting and exit.
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let shutdown = async move {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            eprintln!("pidrive serve: shutting down");
        };
        pidrive_serve::serve(listener, engine, cfg, shutdown).await?;
        anyhow::Ok(())
    })
}
