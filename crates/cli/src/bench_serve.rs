//! `pidrive bench serve`: end-to-end latency and throughput of `pidrive serve` over loopback.
//!
//! The server runs in this process on its own runtime and port (127.0.0.1, a free port), exactly
//! as `pidrive serve` runs it; the clients are `pidrive_serve::client` (Rust, tokio-tungstenite),
//! each sending one request at a time as openpi's client does. Latency is the client's: request
//! frame sent → reply frame decoded.

use crate::serve_cmd::{LimitArgs, ModelSource, runtime};
use anyhow::Result;
use clap::Args;
use pidrive_serve::client::{Client, Reply, field, observation};
use pidrive_serve::rmpv::Value;
use std::time::Instant;

#[derive(Args, Clone, Debug)]
pub struct ServeBenchArgs {
    #[command(flatten)]
    pub model: ModelSource,
    /// Concurrency levels: this many clients at once, one after the other.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    pub clients: Vec<usize>,
    /// Timed requests per level, over all its clients (after one warm-up request per client).
    #[arg(long, default_value_t = 160)]
    pub requests: usize,
    /// Side of the square uint8 camera frame each request carries (the server resizes it).
    #[arg(long, default_value_t = 224)]
    pub frame: usize,
    #[command(flatten)]
    pub limits: LimitArgs,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

const PROMPTS: [&str; 4] = ["follow lane", "turn left", "turn right", "change lane left"];

fn request(frame: usize, client: usize, i: usize) -> Vec<u8> {
    let rgb: Vec<u8> = (0..frame * frame * 3).map(|p| ((p * 7 + client * 31 + i) % 251) as u8).collect();
    let state = [8.0 + (i % 5) as f32, 0.1, 0.002 * (client % 3) as f32, 0.01];
    observation(frame, frame, rgb, state, PROMPTS[(client + i) % PROMPTS.len()], None)
}

fn timing(reply: &Value, key: &str) -> f64 {
    field(reply, "server_timing").and_then(|t| field(t, key)).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

pub fn run(args: &ServeBenchArgs) -> Result<()> {
    let engine = args.model.engine()?;
    let info = pidrive_serve::Engine::info(&engine);
    let cfg = args.limits.config(None, false)?;
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || -> Result<()> {
        runtime()?.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
            addr_tx.send(listener.local_addr()?)?;
            pidrive_serve::serve(listener, engine, cfg, async move {
                let _ = stop_rx.await;
            })
            .await?;
            anyhow::Ok(())
        })
    });
    let url = format!("ws://{}", addr_rx.recv()?);
    let rt = runtime()?;
    for &clients in &args.clients {
        let clients = clients.max(1);
        let per_client = args.requests.div_ceil(clients).max(1);
        let frame = args.frame;
        let (lat, infer, batch, wall) = rt.block_on(async {
            let mut conns = Vec::new();
            for c in 0..clients {
                let mut client = Client::connect(&url, None).await?;
                match client.send_raw(request(frame, c, usize::MAX / 2)).await? {
                    Reply::Ok(_) => {}
                    Reply::Error(e) => anyhow::bail!("warm-up request failed: {e}"),
                }
                conns.push(client);
            }
            let start = Instant::now();
            let tasks: Vec<_> = conns
                .into_iter()
                .enumerate()
                .map(|(c, mut client)| {
                    tokio::spawn(async move {
                        let mut out = Vec::with_capacity(per_client);
                        for i in 0..per_client {
                            let bytes = request(frame, c, i);
                            let t = Instant::now();
                            let reply = match client.send_raw(bytes).await? {
                                Reply::Ok(v) => v,
                                Reply::Error(e) => anyhow::bail!("request failed: {e}"),
                            };
                            out.push((
                                t.elapsed().as_secs_f64() * 1e3,
                                timing(&reply, "infer_ms"),
                                timing(&reply, "batch_size"),
                            ));
                        }
                        client.close().await;
                        anyhow::Ok(out)
                    })
                })
                .collect();
            let mut rows = Vec::new();
            for t in tasks {
                rows.extend(t.await??);
            }
            let wall = start.elapsed().as_secs_f64();
            let lat: Vec<f64> = rows.iter().map(|r| r.0).collect();
            let infer: Vec<f64> = rows.iter().map(|r| r.1).collect();
            let batch: Vec<f64> = rows.iter().map(|r| r.2).collect();
            anyhow::Ok((lat, infer, batch, wall))
        })?;
        let mut sorted = lat.clone();
        sorted.sort_by(f64::total_cmp);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let row = serde_json::json!({
            "preset": info.preset,
            "random_weights": info.checkpoint.is_none(),
            "clients": clients,
            "requests": lat.len(),
            "frame": format!("{frame}x{frame}x3 uint8"),
            "p50_ms": percentile(&sorted, 0.50),
            "p99_ms": percentile(&sorted, 0.99),
            "mean_ms": mean(&lat),
            "throughput_rps": lat.len() as f64 / wall,
            "mean_infer_ms": mean(&infer),
            "mean_batch": mean(&batch),
            "max_batch": args.limits.max_batch,
        });
        println!("{row}");
    }
    let _ = stop_tx.send(());
    server.join().map_err(|_| anyhow::anyhow!("server thread panicked"))??;
    Ok(())
}
