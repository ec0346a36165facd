//! Where data-parallel replicas run (docs/DESIGN.md §4, "Data parallel").
//!
//! On the CPU every replica shares burn's one Flex device and the host kernels' rayon pool
//! (`pidrive_model::host_matmul`, `host_attention`): their products and attention heads are
//! that pool's tasks. A replica in a thread of its own keeps the pool's workers idle while it
//! runs burn's single-threaded element-wise ops, and its own thread competes with them for the
//! cores. Run as tasks of the same pool instead, the replicas keep every worker busy: a worker
//! whose replica is in an element-wise op takes over the other replica's product blocks
//! (work stealing). Measured on two cores, `pidrive bench model --replicas 2`, batch 8, threads
//! against pool tasks in alternating runs: tiny 113–131 → 103–108 ms a step, small 453–455 →
//! 403–411 ms (the bench file's row, benches/results/2026-12-18b-model.md: 100.1 / 393.0 ms).
//! GPU replicas keep threads of their own: each blocks on its device, which a pool worker must
//! not.

use anyhow::{Result, anyhow};
use std::panic::{AssertUnwindSafe, catch_unwind};

/// Runs every job and returns their results in the jobs' order: as tasks of the host kernels'
/// rayon pool when `on_pool`, else each in a thread of its own. A job that panics is an error
/// (the others still finish).
pub fn run_replicas<T, F>(jobs: Vec<F>, on_pool: bool) -> Result<Vec<T>>
where
    T: Send,
    F: FnOnce() -> Result<T> + Send,
{
    let outs: Vec<Option<Result<T>>> = if on_pool {
        let mut slots: Vec<Option<Result<T>>> = jobs.iter().map(|_| None).collect();
        rayon::scope(|s| {
            for (slot, job) in slots.iter_mut().zip(jobs) {
                s.spawn(move |_| *slot = catch_unwind(AssertUnwindSafe(job)).ok());
            }
        });
        slots
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = jobs.into_iter().map(|job| s.spawn(job)).collect();
            handles.into_iter().map(|h| h.join().ok()).collect()
        })
    };
    outs.into_iter().map(|o| o.unwrap_or_else(|| Err(anyhow!("a data-parallel replica panicked")))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_the_jobs_order_on_the_pool_and_on_threads() {
        for on_pool in [true, false] {
            let jobs: Vec<_> = (0..5).map(|i| move || Ok::<_, anyhow::Error>(i * 10)).collect();
            assert_eq!(run_replicas(jobs, on_pool).unwrap(), vec![0, 10, 20, 30, 40], "on_pool = {on_pool}");
        }
    }

    #[test]
    fn a_panicking_replica_is_an_error_and_the_others_finish() {
        for on_pool in [true, false] {
            let done = std::sync::atomic::AtomicUsize::new(0);
            let jobs: Vec<Box<dyn FnOnce() -> Result<usize> + Send + '_>> = vec![
                Box::new(|| {
                    done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    Ok(1)
                }),
                Box::new(|| panic!("replica 1 fails")),
                Box::new(|| {
                    done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    Ok(3)
                }),
            ];
            let err = run_replicas(jobs, on_pool).unwrap_err();
            assert!(err.to_string().contains("replica panicked"), "{err}");
            assert_eq!(done.load(std::sync::atomic::Ordering::SeqCst), 2, "on_pool = {on_pool}");
        }
    }

    #[test]
    fn a_replicas_error_is_returned_as_it_is() {
        let jobs: Vec<Box<dyn FnOnce() -> Result<usize> + Send>> =
            vec![Box::new(|| Ok(1)), Box::new(|| Err(anyhow!("step 3: the loss is NaN")))];
        let err = run_replicas(jobs, true).unwrap_err();
        assert_eq!(err.to_string(), "step 3: the loss is NaN");
    }
}
