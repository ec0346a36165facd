//! The hostile clients of `pidrive bench serve --abusive N --idle M`: sockets that finish the
//! handshake and then say nothing, and clients that send bad requests back to back.
//!
//! Every abusive request must be answered with an error frame (or, for the kinds that end a
//! connection, a close), never with a reply; the bench counts both, and any abusive request that
//! was answered as if it were good.

use pidrive_serve::abuse::{ABUSE_KINDS, abusive_message};
use pidrive_serve::client::{Client, Reply};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What the abusive clients saw over one level.
#[derive(Default)]
pub struct AbuseCounts {
    pub sent: AtomicU64,
    pub error_frames: AtomicU64,
    /// Connections the server closed (then the client reconnects).
    pub closed: AtomicU64,
    /// Abusive requests answered with a reply: must stay 0.
    pub answered: AtomicU64,
}

/// Starts `n` abusive clients on the current runtime; they run until `stop` is set.
pub fn spawn_abusers(
    url: &str,
    n: usize,
    stop: Arc<AtomicBool>,
    counts: Arc<AbuseCounts>,
) -> Vec<tokio::task::JoinHandle<()>> {
    (0..n)
        .map(|c| {
            let (url, stop, counts) = (url.to_string(), stop.clone(), counts.clone());
            tokio::spawn(async move { abuse(&url, c, &stop, &counts).await })
        })
        .collect()
}

async fn abuse(url: &str, client: usize, stop: &AtomicBool, counts: &AbuseCounts) {
    let mut i = client;
    while !stop.load(Ordering::Relaxed) {
        let Ok(mut conn) = Client::connect(url, None).await else {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        };
        while !stop.load(Ordering::Relaxed) {
            let kind = ABUSE_KINDS[i % ABUSE_KINDS.len()];
            i += 1;
            counts.sent.fetch_add(1, Ordering::Relaxed);
            match conn.send_message(abusive_message(kind, i)).await {
                Ok(Reply::Error(_)) => counts.error_frames.fetch_add(1, Ordering::Relaxed),
                Ok(Reply::Ok(_)) => counts.answered.fetch_add(1, Ordering::Relaxed),
                Err(_) => {
                    counts.closed.fetch_add(1, Ordering::Relaxed);
                    break;
                }
            };
        }
    }
}

/// Opens `n` connections that finish the handshake, read the metadata and then stay silent.
pub async fn open_idle(url: &str, n: usize) -> anyhow::Result<Vec<Client>> {
    let mut idle = Vec::with_capacity(n);
    for _ in 0..n {
        idle.push(Client::connect(url, None).await?);
    }
    Ok(idle)
}

/// Connects, retrying while the server refuses (503: every slot held) for up to `patience`;
/// returns the client and how long it waited to be let in.
pub async fn connect_patiently(url: &str, patience: Duration) -> anyhow::Result<(Client, Duration)> {
    let start = Instant::now();
    loop {
        match Client::connect(url, None).await {
            Ok(c) => return Ok((c, start.elapsed())),
            Err(_) if start.elapsed() < patience => tokio::time::sleep(Duration::from_millis(50)).await,
            Err(e) => return Err(e.context(format!("not let in within {:.0} s", patience.as_secs_f64()))),
        }
    }
}
