//! The tokio server: plain HTTP for `GET /healthz`, websocket for everything else.
//!
//! Each connection reads its HTTP request head itself (so `/healthz`, the API key and the client
//! limit are answered without a websocket), then hands the stream to tungstenite. On a websocket:
//! the metadata frame, then request → reply, one at a time, as openpi's client expects.
//!
//! Back-pressure, and what bounds memory: at most `max_clients` connections (more are refused
//! with HTTP 503), at most one request in flight per connection (a client that sends ahead has
//! one frame buffered and is not read further), messages capped at `max_message_bytes` by the
//! websocket layer before the payload is read, and a queue of `queue_capacity` jobs in front of
//! the model: a request that finds it full is answered at once with a `server busy` error frame
//! (the client may retry), never held in an unbounded backlog.
//!
//! Errors: a bad request gets a text frame saying what is wrong and the connection stays open
//! (openpi closes it; keeping it is what lets the next good request on the same client succeed).
//! An oversized message gets a text frame and a close (1009), since the rest of its frame is never
//! read. A panic while handling one request becomes that request's error frame, which says an
//! internal error happened and nothing of the panic; the panic is logged (`log_panics_briefly`).

use crate::engine::Engine;
use crate::protocol::{self, Limits, Timing};
use crate::worker::{self, BatchConfig, Job};
use futures_util::{SinkExt, StreamExt};
use pidrive_core::kinematics::{DT_S, action_to_traj};
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError, ProtocolError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Bytes, Message};

/// Server settings (`pidrive serve` flags).
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// When set, a websocket client must send `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    pub max_message_bytes: usize,
    pub max_clients: usize,
    pub queue_capacity: usize,
    pub batch: BatchConfig,
    /// A websocket client that sends nothing for this long (between requests) is closed and
    /// its slot freed.
    pub idle_timeout: Duration,
    /// Log connections to stderr.
    pub log: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            api_key: None,
            max_message_bytes: 32 << 20,
            max_clients: 64,
            queue_capacity: 32,
            batch: BatchConfig { max_batch: 16, batch_wait: Duration::ZERO },
            idle_timeout: Duration::from_secs(60),
            log: true,
        }
    }
}

/// Longest HTTP request head we read (browsers send a few KiB at most).
const MAX_HEAD_BYTES: usize = 16 << 10;
/// A connection that has not sent its request head by then is dropped.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

struct Shared {
    cfg: ServeConfig,
    metadata: Vec<u8>,
    image_size: usize,
    queue: mpsc::Sender<Job>,
    clients: Arc<Semaphore>,
    /// The noise seed of a request that gives none: requests in arrival order, from 0.
    next_seed: AtomicU64,
}

/// Serves `engine` on `listener` until `shutdown` completes.
pub async fn serve<E: Engine>(
    listener: TcpListener,
    engine: E,
    cfg: ServeConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> io::Result<()> {
    let info = engine.info();
    let limits = Limits {
        max_message_bytes: cfg.max_message_bytes,
        max_batch: cfg.batch.max_batch,
        queue_capacity: cfg.queue_capacity,
        max_clients: cfg.max_clients,
    };
    let (queue, jobs) = mpsc::channel(cfg.queue_capacity.max(1));
    let _worker = worker::spawn(engine, jobs, cfg.batch);
    let shared = Arc::new(Shared {
        metadata: protocol::to_bytes(&protocol::metadata(&info, &limits)),
        image_size: info.image_size,
        queue,
        clients: Arc::new(Semaphore::new(cfg.max_clients.max(1))),
        next_seed: AtomicU64::new(0),
        cfg,
    });
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => return Ok(()),
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let shared = shared.clone();
                    tokio::spawn(async move {
                        if let Err(e) = handle_connection(stream, &shared).await
                            && shared.cfg.log
                        {
                            eprintln!("pidrive serve: {peer}: {e}");
                        }
                    });
                }
                // Out of file descriptors and the like: keep serving the connections we have.
                Err(e) => {
                    eprintln!("pidrive serve: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
        }
    }
}

/// Makes every panic one line on stderr, `pidrive serve: internal error: panicked at FILE:LINE: MESSAGE`,
/// without the backtrace note (the client that caused it got an error frame without either). With
/// `RUST_BACKTRACE` set the standard hook runs instead, backtrace and all. Process-wide: `pidrive
/// serve` installs it at start.
pub fn log_panics_briefly() {
    if std::env::var_os("RUST_BACKTRACE").is_some() {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let message = info.to_string().replace('\n', " ");
        eprintln!("pidrive serve: internal error: {message}");
    }));
}

/// The parts of an HTTP request head we look at.
struct Head {
    method: String,
    path: String,
    upgrade_websocket: bool,
    authorization: Option<String>,
}

fn find_head_end(buf: &[u8]) -> Option<usize> {
    buf.windows(4).position(|w| w == b"\r\n\r\n").map(|p| p + 4)
}

fn parse_head(buf: &[u8]) -> io::Result<Head> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    req.parse(buf).map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("bad HTTP request: {e}")))?;
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .map(|h| String::from_utf8_lossy(h.value).into_owned())
    };
    Ok(Head {
        method: req.method.unwrap_or_default().to_string(),
        path: req.path.unwrap_or("/").split('?').next().unwrap_or("/").to_string(),
        upgrade_websocket: header("upgrade").is_some_and(|u| u.to_ascii_lowercase().contains("websocket")),
        authorization: header("authorization"),
    })
}

async fn respond(stream: &mut TcpStream, status: &str, body: &str) -> io::Result<()> {
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes()).await?;
    stream.shutdown().await
}

/// Constant-time comparison of the presented key with ours.
fn key_matches(authorization: Option<&str>, key: &str) -> bool {
    let Some(value) = authorization.map(str::trim) else { return false };
    let Some(presented) = value.get(..8).filter(|p| p.eq_ignore_ascii_case("api-key ")).map(|_| value[8..].trim())
    else {
        return false;
    };
    let (a, b) = (presented.as_bytes(), key.as_bytes());
    // Every byte of our key is compared whatever the presented length (a missing byte compares
    // as 0 and the lengths' difference joins the result): no early return that times the length.
    let diff =
        b.iter().enumerate().fold(a.len() ^ b.len(), |acc, (i, y)| acc | (a.get(i).copied().unwrap_or(0) ^ y) as usize);
    diff == 0
}

async fn handle_connection(mut stream: TcpStream, shared: &Shared) -> io::Result<()> {
    let _ = stream.set_nodelay(true);
    let mut buf = Vec::with_capacity(1024);
    let head_len = tokio::time::timeout(HEAD_TIMEOUT, async {
        let mut chunk = [0u8; 4096];
        loop {
            if let Some(end) = find_head_end(&buf) {
                return Ok(end);
            }
            if buf.len() > MAX_HEAD_BYTES {
                return Err(io::Error::new(io::ErrorKind::InvalidData, "HTTP request head too large"));
            }
            let n = stream.read(&mut chunk).await?;
            if n == 0 {
                return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "closed before the request head"));
            }
            buf.extend_from_slice(&chunk[..n]);
        }
    })
    .await
    .map_err(|_| io::Error::new(io::ErrorKind::TimedOut, "no request head within 10 s"))??;
    let head = parse_head(&buf[..head_len])?;

    if head.path == "/healthz" {
        return respond(&mut stream, "200 OK", "OK\n").await;
    }
    if !head.upgrade_websocket {
        let body = "pidrive serve speaks openpi's websocket protocol (connect with openpi_client's \
                    WebsocketClientPolicy); GET /healthz answers 200\n";
        return respond(
            &mut stream,
            if head.method == "GET" { "426 Upgrade Required" } else { "405 Method Not Allowed" },
            body,
        )
        .await;
    }
    if let Some(key) = &shared.cfg.api_key
        && !key_matches(head.authorization.as_deref(), key)
    {
        let body = "invalid or missing API key: send the header `Authorization: Api-Key <key>` \
                    (openpi_client: WebsocketClientPolicy(host, port, api_key=...))\n";
        return respond(&mut stream, "401 Unauthorized", body).await;
    }
    let Ok(_permit) = shared.clients.clone().try_acquire_owned() else {
        let body = format!("server full: {} clients connected; retry later\n", shared.cfg.max_clients);
        return respond(&mut stream, "503 Service Unavailable", &body).await;
    };

    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.cfg.max_message_bytes))
        .max_frame_size(Some(shared.cfg.max_message_bytes));
    let rewound = Rewind { prefix: buf, pos: 0, inner: stream };
    let ws = tokio_tungstenite::accept_hdr_async_with_config(rewound, |_: &_, resp| Ok(resp), Some(config))
        .await
        .map_err(|e| io::Error::other(format!("websocket handshake: {e}")))?;
    session(ws, shared).await;
    Ok(())
}

type Ws = WebSocketStream<Rewind>;

/// Answers a read error: an oversized message gets an error frame, its payload is read and
/// dropped (so the client, still sending, sees the frame rather than a reset), then a close.
async fn read_failed(ws: &mut Ws, e: WsError) {
    let WsError::Capacity(cap) = &e else { return };
    let (text, size) = match cap {
        CapacityError::MessageTooLong { size, max_size } => (
            format!(
                "message too large ({size} bytes, the limit is {max_size}: pidrive serve --max-message-mb); closing the connection"
            ),
            *size,
        ),
        other => (format!("message too large ({other}); closing the connection"), 0),
    };
    let _ = ws.send(Message::text(text)).await;
    // tungstenite has already buffered up to its read buffer (128 KiB) of the payload.
    let mut remaining = size.saturating_sub(256 << 10);
    let mut scratch = vec![0u8; 64 << 10];
    let drain = async {
        loop {
            let wait = if remaining > 0 { Duration::from_secs(5) } else { Duration::from_millis(200) };
            match tokio::time::timeout(wait, ws.get_mut().read(&mut scratch)).await {
                Ok(Ok(n)) if n > 0 => remaining = remaining.saturating_sub(n),
                _ => break,
            }
        }
    };
    let _ = tokio::time::timeout(Duration::from_secs(60), drain).await;
    let _ = ws.close(Some(CloseFrame { code: CloseCode::Size, reason: "message too large".into() })).await;
}

/// `frame` (binary or text) as one unmasked server frame (RFC 6455 §5.2) written straight to
/// the socket, then the socket's shutdown.
async fn write_raw_frame(stream: &mut Rewind, frame: &Message) -> io::Result<()> {
    let (opcode, payload): (u8, &[u8]) = match frame {
        Message::Binary(b) => (0x2, b),
        Message::Text(t) => (0x1, t.as_bytes()),
        _ => return Ok(()),
    };
    let n = payload.len();
    let mut head = vec![0x80 | opcode];
    match n {
        0..=125 => head.push(n as u8),
        126..=0xffff => {
            head.push(126);
            head.extend_from_slice(&(n as u16).to_be_bytes());
        }
        _ => {
            head.push(127);
            head.extend_from_slice(&(n as u64).to_be_bytes());
        }
    }
    stream.write_all(&head).await?;
    stream.write_all(payload).await?;
    stream.shutdown().await
}

/// Closes a connection that sent nothing for `idle` (its slot is freed when the session ends).
async fn close_idle(ws: &mut Ws, idle: Duration) {
    let reason = format!("idle for {:.0} s", idle.as_secs_f64());
    let _ = ws.close(Some(CloseFrame { code: CloseCode::Policy, reason: reason.into() })).await;
}

async fn session(mut ws: Ws, shared: &Shared) {
    if ws.send(Message::binary(shared.metadata.clone())).await.is_err() {
        return;
    }
    let mut prev_total_ms = None;
    let mut buffered: Option<Message> = None;
    let mut read_closed = false;
    loop {
        let msg = match buffered.take() {
            Some(m) => m,
            None => match tokio::time::timeout(shared.cfg.idle_timeout, ws.next()).await {
                Err(_) => return close_idle(&mut ws, shared.cfg.idle_timeout).await,
                Ok(None) => return,
                Ok(Some(Ok(m))) => m,
                Ok(Some(Err(e))) => return read_failed(&mut ws, e).await,
            },
        };
        let received = Instant::now();
        let data = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                let text = "requests must be binary frames of msgpack (openpi msgpack_numpy), got a text frame";
                if ws.send(Message::text(text)).await.is_err() {
                    return;
                }
                continue;
            }
            Message::Close(_) => return,
            _ => continue, // ping/pong: tungstenite answers pings itself
        };
        let outcome = match submit(shared, data, received).await {
            Err(text) => Err(text),
            Ok((mut rx, speed_mps, seed)) => {
                let result = loop {
                    tokio::select! {
                        r = &mut rx => break r,
                        m = ws.next(), if buffered.is_none() && !read_closed => match m {
                            // A half-closed socket (the client shut its sending side; tungstenite
                            // reads the EOF as a reset): answer the request in flight, then end
                            // the session.
                            None | Some(Err(WsError::Protocol(ProtocolError::ResetWithoutClosingHandshake))) => {
                                read_closed = true
                            }
                            Some(Ok(Message::Close(_))) => return,
                            Some(Ok(m @ (Message::Binary(_) | Message::Text(_)))) => buffered = Some(m),
                            Some(Ok(_)) => {}
                            Some(Err(e)) => return read_failed(&mut ws, e).await,
                        },
                    }
                };
                match result {
                    Err(_) => Err("the inference worker stopped; the server is shutting down".to_string()),
                    Ok(Err(text)) => Err(text),
                    Ok(Ok(out)) => {
                        let trajectory = action_to_traj(&out.actions, speed_mps, DT_S);
                        let finite = out.actions.iter().flatten().all(|v| v.is_finite())
                            && trajectory.iter().all(|p| p.x.is_finite() && p.y.is_finite() && p.heading.is_finite());
                        if finite {
                            let timing = Timing {
                                infer_ms: out.infer_ms,
                                queue_ms: out.queue_ms,
                                total_ms: received.elapsed().as_secs_f64() * 1e3,
                                batch_size: out.batch_size,
                                prev_total_ms,
                            };
                            Ok(protocol::encode_reply(&out.actions, &trajectory, seed, &timing))
                        } else {
                            Err("the model produced non-finite actions (check the checkpoint and its norm stats)"
                                .into())
                        }
                    }
                }
            }
        };
        let frame = match outcome {
            Ok(bytes) => Message::binary(bytes),
            Err(text) => Message::text(text),
        };
        if read_closed {
            // tungstenite will not write after its reader met the EOF: the reply goes out as
            // one raw frame on the socket, whose sending side is still open.
            let _ = write_raw_frame(ws.get_mut(), &frame).await;
            return;
        }
        if ws.send(frame).await.is_err() {
            return;
        }
        prev_total_ms = Some(received.elapsed().as_secs_f64() * 1e3);
    }
}

type Pending = (tokio::sync::oneshot::Receiver<Result<worker::JobOutput, String>>, f64, u64);

/// Validates a request and queues it for the model; the error is the client's error frame.
///
/// The msgpack structure check and the decode run on tokio's blocking pool, never on the async
/// workers that serve every connection: a large request costs its own thread, not everyone's
/// latency. A panic there is logged by the panic hook and answered without its text.
async fn submit(shared: &Shared, data: Bytes, received: Instant) -> Result<Pending, String> {
    let image_size = shared.image_size;
    let parsed = tokio::task::spawn_blocking(move || protocol::parse_request(&data, image_size))
        .await
        .map_err(|_| INTERNAL_ERROR_READING.to_string())?
        .map_err(|e| format!("invalid request: {e}"))?;
    let seed = parsed.noise_seed.unwrap_or_else(|| shared.next_seed.fetch_add(1, Ordering::Relaxed));
    let speed_mps = parsed.state.speed_mps;
    let (reply, rx) = tokio::sync::oneshot::channel();
    let job = Job { request: parsed, seed, enqueued: received, reply };
    match shared.queue.try_send(job) {
        Ok(()) => Ok((rx, speed_mps, seed)),
        Err(mpsc::error::TrySendError::Full(_)) => Err(format!(
            "server busy: {} requests already queued for the model; retry shortly",
            shared.cfg.queue_capacity
        )),
        Err(mpsc::error::TrySendError::Closed(_)) => {
            Err("the inference worker stopped; the server is shutting down".into())
        }
    }
}

/// What a client is told of a panic while its request was read (the server's log has the rest).
const INTERNAL_ERROR_READING: &str = "internal error while reading the request (logged by the server)";

/// A TCP stream whose first bytes (the request head we already read) are replayed.
pub struct Rewind {
    prefix: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl AsyncRead for Rewind {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        if self.pos < self.prefix.len() {
            let n = buf.remaining().min(self.prefix.len() - self.pos);
            let start = self.pos;
            buf.put_slice(&self.prefix[start..start + n]);
            self.pos += n;
            if self.pos == self.prefix.len() {
                self.prefix = Vec::new();
                self.pos = 0;
            }
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Rewind {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn api_keys_compare_exactly() {
        assert!(key_matches(Some("Api-Key s3cret"), "s3cret"));
        assert!(key_matches(Some("api-key  s3cret "), "s3cret"));
        assert!(!key_matches(Some("Api-Key s3cre"), "s3cret"));
        assert!(!key_matches(Some("Bearer s3cret"), "s3cret"));
        assert!(!key_matches(Some("Api-Key"), "s3cret"));
        assert!(!key_matches(None, "s3cret"));
        assert!(!key_matches(Some("Api-Key s3cret2"), "s3cret"), "a longer key with our key as its prefix");
        assert!(!key_matches(Some("Api-Key "), "s3cret"));
    }

    #[test]
    fn request_heads_are_parsed() {
        let h = parse_head(b"GET /healthz?x=1 HTTP/1.1\r\nHost: a\r\n\r\n").unwrap();
        assert_eq!((h.method.as_str(), h.path.as_str(), h.upgrade_websocket), ("GET", "/healthz", false));
        let h = parse_head(b"GET / HTTP/1.1\r\nUpgrade: WebSocket\r\nAuthorization: Api-Key k\r\n\r\n").unwrap();
        assert!(h.upgrade_websocket);
        assert_eq!(h.authorization.as_deref(), Some("Api-Key k"));
    }
}
