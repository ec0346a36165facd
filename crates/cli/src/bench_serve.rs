//! `pidrive bench serve`: end-to-end latency and throughput of `pidrive serve` over loopback.
//!
//! The server runs in this process on its own runtime and port (127.0.0.1, a free port), exactly
//! as `pidrive serve` runs it; the clients are `pidrive_serve::client` (Rust, tokio-tungstenite),
//! each sending one request at a time as openpi's client does. Latency is the client's: request
//! frame sent → reply frame decoded.
//!
//! Under attack (`--abusive N`, `--idle M`, `serve_load`): M sockets that finished the handshake
//! stay silent through every level, and N clients send bad requests back to back while the good
//! clients are timed; the good clients connect patiently (a 503 is retried), and the row says how
//! long the first one waited to be let in.

use crate::serve_cmd::{LimitArgs, ModelSource, runtime};
use crate::serve_load::{AbuseCounts, connect_patiently, open_idle, spawn_abusers};
use anyhow::Result;
use clap::Args;
use pidrive_serve::client::{Client, Reply, field, observation};
use pidrive_serve::rmpv::Value;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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
    /// Sockets that finish the websocket handshake and then stay silent, held through every level
    /// (they count against `--max-clients` until `--idle-timeout-s` closes them).
    #[arg(long, default_value_t = 0)]
    pub idle: usize,
    /// Clients sending bad requests back to back while each level is timed.
    #[arg(long, default_value_t = 0)]
    pub abusive: usize,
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

/// One level's timed good requests: (latency ms, infer ms, batch size) per request, the wall
/// seconds, and how long the first client waited to be let in.
type Level = (Vec<(f64, f64, f64)>, f64, Duration);

async fn level(url: &str, clients: usize, per_client: usize, frame: usize, patience: Duration) -> Result<Level> {
    let mut conns = Vec::new();
    let mut admitted_after = Duration::ZERO;
    for c in 0..clients {
        let (mut client, waited) = connect_patiently(url, patience).await?;
        admitted_after = admitted_after.max(waited);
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
        .map(|(c, client)| tokio::spawn(timed_requests(client, c, per_client, frame)))
        .collect();
    let mut rows = Vec::new();
    for t in tasks {
        rows.extend(t.await??);
    }
    Ok((rows, start.elapsed().as_secs_f64(), admitted_after))
}

async fn timed_requests(mut client: Client, c: usize, n: usize, frame: usize) -> Result<Vec<(f64, f64, f64)>> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let bytes = request(frame, c, i);
        let t = Instant::now();
        let reply = match client.send_raw(bytes).await? {
            Reply::Ok(v) => v,
            Reply::Error(e) => anyhow::bail!("request failed: {e}"),
        };
        out.push((t.elapsed().as_secs_f64() * 1e3, timing(&reply, "infer_ms"), timing(&reply, "batch_size")));
    }
    client.close().await;
    Ok(out)
}

pub fn run(args: &ServeBenchArgs) -> Result<()> {
    let engine = args.model.engine()?;
    let info = pidrive_serve::Engine::info(&engine);
    let cfg = args.limits.config(None, false)?;
    // A good client refused because idle sockets hold every slot waits for the idle timeout.
    let patience = cfg.idle_timeout * 2 + Duration::from_secs(10);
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
    let idle = rt.block_on(open_idle(&url, args.idle))?;
    for &clients in &args.clients {
        let clients = clients.max(1);
        let per_client = args.requests.div_ceil(clients).max(1);
        let stop = Arc::new(AtomicBool::new(false));
        let counts = Arc::new(AbuseCounts::default());
        let ((rows, wall, admitted_after), abusers) = rt.block_on(async {
            let abusers = spawn_abusers(&url, args.abusive, stop.clone(), counts.clone());
            let timed = level(&url, clients, per_client, args.frame, patience).await;
            stop.store(true, Ordering::Relaxed);
            anyhow::Ok((timed?, abusers))
        })?;
        rt.block_on(async {
            for a in abusers {
                let _ = a.await;
            }
        });
        let row = level_row(args, &info, clients, &rows, wall, admitted_after, &counts);
        println!("{row}");
    }
    drop(idle);
    let _ = stop_tx.send(());
    server.join().map_err(|_| anyhow::anyhow!("server thread panicked"))??;
    Ok(())
}

fn level_row(
    args: &ServeBenchArgs,
    info: &pidrive_serve::ModelInfo,
    clients: usize,
    rows: &[(f64, f64, f64)],
    wall: f64,
    admitted_after: Duration,
    abuse: &AbuseCounts,
) -> serde_json::Value {
    let lat: Vec<f64> = rows.iter().map(|r| r.0).collect();
    let mut sorted = lat.clone();
    sorted.sort_by(f64::total_cmp);
    let mean = |part: fn(&(f64, f64, f64)) -> f64| rows.iter().map(part).sum::<f64>() / rows.len() as f64;
    let count = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
    serde_json::json!({
        "preset": info.preset,
        "random_weights": info.checkpoint.is_none(),
        "clients": clients,
        "requests": lat.len(),
        "frame": format!("{0}x{0}x3 uint8", args.frame),
        "p50_ms": percentile(&sorted, 0.50),
        "p99_ms": percentile(&sorted, 0.99),
        "mean_ms": mean(|r| r.0),
        "throughput_rps": lat.len() as f64 / wall,
        "mean_infer_ms": mean(|r| r.1),
        "mean_batch": mean(|r| r.2),
        "max_batch": args.limits.max_batch,
        "idle_sockets": args.idle,
        "max_clients": args.limits.max_clients,
        "idle_timeout_s": args.limits.idle_timeout_s,
        "admitted_after_ms": admitted_after.as_secs_f64() * 1e3,
        "abusive_clients": args.abusive,
        "abusive_sent": count(&abuse.sent),
        "abusive_error_frames": count(&abuse.error_frames),
        "abusive_closed": count(&abuse.closed),
        "abusive_answered": count(&abuse.answered),
    })
}
