//! The inference worker: one OS thread owns the engine (the model's tensors never cross threads)
//! and drains a bounded queue, batching requests that are waiting together into one model call.
//!
//! A panic inside the engine is caught (the client is told only that one happened); a failed
//! batch of several requests is retried one request at a time, so a request that breaks the model
//! fails alone.

use crate::engine::Engine;
use crate::protocol::InferRequest;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

/// One request waiting for the model.
pub struct Job {
    pub request: InferRequest,
    pub seed: u64,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<JobOutput, String>>,
}

/// The model's answer to one job.
#[derive(Clone, Debug)]
pub struct JobOutput {
    pub actions: Vec<[f64; 2]>,
    pub infer_ms: f64,
    pub queue_ms: f64,
    pub batch_size: usize,
}

#[derive(Clone, Copy, Debug)]
pub struct BatchConfig {
    /// At most this many requests per model call.
    pub max_batch: usize,
    /// After the first request of a batch arrives, wait up to this long for more (0: take only
    /// what is already queued).
    pub batch_wait: Duration,
}

/// Runs until every sender is dropped.
pub fn spawn<E: Engine>(
    mut engine: E,
    mut queue: mpsc::Receiver<Job>,
    cfg: BatchConfig,
) -> std::thread::JoinHandle<()> {
    std::thread::Builder::new()
        .name("pidrive-infer".into())
        .spawn(move || {
            while let Some(first) = queue.blocking_recv() {
                let mut jobs = vec![first];
                let deadline = Instant::now() + cfg.batch_wait;
                while jobs.len() < cfg.max_batch.max(1) {
                    match queue.try_recv() {
                        Ok(job) => jobs.push(job),
                        Err(mpsc::error::TryRecvError::Empty) if Instant::now() < deadline => {
                            std::thread::sleep(Duration::from_micros(200))
                        }
                        Err(_) => break,
                    }
                }
                // A client that went away while queued costs no model time.
                jobs.retain(|j| !j.reply.is_closed());
                if !jobs.is_empty() {
                    run_batch(&mut engine, jobs);
                }
            }
        })
        .expect("spawning the inference thread")
}

fn infer_guarded<E: Engine>(engine: &mut E, jobs: &[Job]) -> Result<Vec<Vec<[f64; 2]>>, String> {
    let requests: Vec<&InferRequest> = jobs.iter().map(|j| &j.request).collect();
    let seeds: Vec<u64> = jobs.iter().map(|j| j.seed).collect();
    match catch_unwind(AssertUnwindSafe(|| engine.infer(&requests, &seeds))) {
        Ok(Ok(chunks)) if chunks.len() == jobs.len() => Ok(chunks),
        Ok(Ok(chunks)) => Err(format!("the model returned {} chunks for {} requests", chunks.len(), jobs.len())),
        Ok(Err(e)) => Err(format!("inference failed: {e:#}")),
        // The panic's text and place went to the server's log (`log_panics_briefly`), not to the client.
        Err(_) => Err("internal error during inference: the model panicked (logged by the server)".into()),
    }
}

fn run_batch<E: Engine>(engine: &mut E, jobs: Vec<Job>) {
    let started = Instant::now();
    let result = infer_guarded(engine, &jobs);
    let infer_ms = started.elapsed().as_secs_f64() * 1e3;
    match result {
        Ok(chunks) => {
            let n = jobs.len();
            for (job, actions) in jobs.into_iter().zip(chunks) {
                let queue_ms = started.duration_since(job.enqueued).as_secs_f64() * 1e3;
                let _ = job.reply.send(Ok(JobOutput { actions, infer_ms, queue_ms, batch_size: n }));
            }
        }
        Err(_) if jobs.len() > 1 => {
            for job in jobs {
                run_batch(engine, vec![job]);
            }
        }
        Err(e) => {
            for job in jobs {
                let _ = job.reply.send(Err(e.clone()));
            }
        }
    }
}
