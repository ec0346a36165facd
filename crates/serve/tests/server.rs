//! The server against fake engines: a panic in one request, batching, back-pressure, the client
//! limit, and the real policy engine's batching (same draws whatever the batch).

use burn::prelude::*;
use pidrive_core::scene::{Command, EgoState};
use pidrive_serve::client::{Client, Reply, field, observation};
use pidrive_serve::{BatchConfig, Engine, InferRequest, ModelInfo, PolicyEngine, ServeConfig};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Constant actions; panics on `change lane right`; sleeps `delay` per call; records batch sizes.
struct Fake {
    delay: Duration,
    batches: Arc<Mutex<Vec<usize>>>,
}

impl Engine for Fake {
    fn info(&self) -> ModelInfo {
        ModelInfo {
            preset: "fake".into(),
            image_size: 8,
            num_images: 1,
            action_horizon: 64,
            action_dim: 2,
            num_steps: 1,
            noise_scale: 1.0,
            parameters: 0,
            norm_stats_id: "0".into(),
            checkpoint: None,
        }
    }
    fn infer(&mut self, batch: &[&InferRequest], _seeds: &[u64]) -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
        self.batches.lock().unwrap().push(batch.len());
        std::thread::sleep(self.delay);
        if batch.iter().any(|r| r.command == Command::ChangeLaneRight) {
            panic!("fake engine: refusing to change lane right");
        }
        Ok(batch.iter().map(|_| vec![[0.5, 0.0]; 64]).collect())
    }
}

async fn start(cfg: ServeConfig, delay: Duration) -> (String, Arc<Mutex<Vec<usize>>>) {
    let batches = Arc::new(Mutex::new(Vec::new()));
    let engine = Fake { delay, batches: batches.clone() };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    tokio::spawn(pidrive_serve::serve(listener, engine, ServeConfig { log: false, ..cfg }, std::future::pending()));
    (url, batches)
}

fn request(prompt: &str) -> Vec<u8> {
    observation(4, 6, vec![100; 72], [5.0, 0.0, 0.0, 0.0], prompt, None)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_one_request_fails_only_that_request() {
    let (url, batches) = start(ServeConfig::default(), Duration::from_millis(100)).await;
    let mut tasks = Vec::new();
    for prompt in ["follow lane", "change lane right", "turn left", "drive"] {
        let url = url.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = Client::connect(&url, None).await.unwrap();
            (prompt, c.send_raw(request(prompt)).await.unwrap())
        }));
    }
    for t in tasks {
        match t.await.unwrap() {
            ("change lane right", Reply::Error(e)) => {
                assert!(e.starts_with("internal error during inference"), "{e}");
                assert!(!e.contains("refusing"), "the panic's text reached the client: {e}");
            }
            ("change lane right", Reply::Ok(_)) => panic!("the panicking request succeeded"),
            (_, Reply::Ok(v)) => assert!(field(&v, "trajectory").is_some()),
            (p, Reply::Error(e)) => panic!("{p}: {e}"),
        }
    }
    // The first call batched requests together (one of them the panicking one), then retried alone.
    assert!(batches.lock().unwrap().iter().any(|&b| b > 1), "{:?}", batches.lock().unwrap());
    let mut c = Client::connect(&url, None).await.unwrap();
    assert!(matches!(c.send_raw(request("drive")).await.unwrap(), Reply::Ok(_)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_server_busy_and_recovers() {
    let cfg = ServeConfig {
        queue_capacity: 1,
        batch: BatchConfig { max_batch: 1, batch_wait: Duration::ZERO },
        ..Default::default()
    };
    let (url, _) = start(cfg, Duration::from_millis(300)).await;
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let url = url.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = Client::connect(&url, None).await.unwrap();
            c.send_raw(request("drive")).await.unwrap()
        }));
    }
    let mut busy = 0;
    for t in tasks {
        if let Reply::Error(e) = t.await.unwrap() {
            assert!(e.starts_with("server busy"), "{e}");
            busy += 1;
        }
    }
    assert!((1..4).contains(&busy), "{busy} of 4 busy (one runs, one queues)");
    let mut c = Client::connect(&url, None).await.unwrap();
    assert!(matches!(c.send_raw(request("drive")).await.unwrap(), Reply::Ok(_)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_beyond_the_limit_are_refused_with_503() {
    let (url, _) = start(ServeConfig { max_clients: 1, ..Default::default() }, Duration::ZERO).await;
    let first = Client::connect(&url, None).await.unwrap();
    let err = Client::connect(&url, None).await.err().expect("second client refused").to_string();
    assert!(err.contains("503"), "{err}");
    first.close().await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(Client::connect(&url, None).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_client_is_closed_after_the_idle_timeout_and_its_slot_freed() {
    let cfg = ServeConfig { max_clients: 1, idle_timeout: Duration::from_millis(300), ..Default::default() };
    let (url, _) = start(cfg, Duration::ZERO).await;
    let _silent = Client::connect(&url, None).await.unwrap();
    assert!(Client::connect(&url, None).await.is_err(), "the only slot is taken");
    tokio::time::sleep(Duration::from_millis(800)).await;
    let mut c = Client::connect(&url, None).await.expect("the silent client's slot was freed");
    assert!(matches!(c.send_raw(request("drive")).await.unwrap(), Reply::Ok(_)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_half_closes_after_its_request_still_gets_the_reply() {
    use futures_util::{SinkExt, StreamExt};
    use tokio::io::AsyncWriteExt;
    use tokio_tungstenite::tungstenite::Message;
    let (url, _) = start(ServeConfig::default(), Duration::from_millis(100)).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(url.as_str()).await.unwrap();
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))), "no metadata frame");
    ws.send(Message::binary(request("drive"))).await.unwrap();
    match ws.get_mut() {
        tokio_tungstenite::MaybeTlsStream::Plain(tcp) => tcp.shutdown().await.unwrap(),
        _ => unreachable!("a ws:// connection is plain TCP"),
    }
    let reply = tokio::time::timeout(Duration::from_secs(5), ws.next()).await.expect("a reply within 5 s");
    assert!(matches!(reply, Some(Ok(Message::Binary(_)))), "{reply:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn text_frames_and_garbage_get_error_frames_on_an_open_connection() {
    let (url, _) = start(ServeConfig::default(), Duration::ZERO).await;
    let mut c = Client::connect(&url, None).await.unwrap();
    let Reply::Error(e) = c.send_raw(vec![0x85, 0xa1]).await.unwrap() else { panic!("garbage accepted") };
    assert!(e.contains("not valid msgpack"), "{e}");
    let Reply::Ok(v) = c.send_raw(request("turn right")).await.unwrap() else { panic!("good request failed") };
    let timing = field(&v, "server_timing").unwrap();
    assert_eq!(field(timing, "batch_size").and_then(|b| b.as_u64()), Some(1));
}

#[test]
fn batched_inference_gives_each_request_its_own_draw() {
    let device = Device::flex();
    let cfg = pidrive_model::Pi05Config::debug();
    let model = pidrive_model::Pi05::new(&cfg, &pidrive_model::Weights::random_all(3, &device)).unwrap();
    let norm = pidrive_model::policy::ModelNorm::nominal();
    let policy = pidrive_model::policy::Policy::new(model, norm, Default::default());
    let mut engine = PolicyEngine { policy, device, checkpoint: None };
    let s = cfg.vision.image_size;
    let req = |shade: u8, command| InferRequest {
        rgb: vec![shade; s * s * 3],
        prev_rgb: None,
        state: EgoState::from_array([6.0, 0.1, 0.0, 0.0]),
        command,
        noise_seed: None,
    };
    let reqs = [req(10, Command::TurnLeft), req(200, Command::Drive), req(90, Command::FollowLane)];
    let batched = engine.infer(&reqs.iter().collect::<Vec<_>>(), &[7, 8, 9]).unwrap();
    for (i, r) in reqs.iter().enumerate() {
        let alone = engine.infer(&[r], &[7 + i as u64]).unwrap();
        for (a, b) in alone[0].iter().zip(&batched[i]) {
            assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-5, "request {i}: {a:?} vs {b:?}");
        }
    }
    assert_ne!(batched[0], batched[1]);
}
