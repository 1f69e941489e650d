//! CPU-heavy work off the async reactor.
//!
//! **Choice:** tokio's blocking pool (`spawn_blocking`) gated by a semaphore with one permit per
//! core (by default). `spawn_blocking` alone is sized for blocking I/O (up to 512 threads), so
//! under load it would run hundreds of fits at once on two cores: the same throughput, far worse
//! latency for everyone, and memory per thread. The semaphore bounds the CPU work in flight; the
//! callers beyond it wait as cheap async tasks, served first-come first-served (tokio's
//! semaphore is fair), so one busy stream cannot starve another. A separate rayon pool would
//! bring a second thread pool and a dependency for the same effect. The caller's tracing span is
//! carried into the closure.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::Semaphore;
use tracing::Instrument as _;

/// Why a job did not produce its value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CpuError {
    /// The job panicked (a bug); the message is the panic's, if it was a string.
    #[error("CPU job panicked: {0}")]
    Panicked(String),
    /// The pool was closed or the runtime is shutting down.
    #[error("CPU pool is shut down")]
    Closed,
}

/// A bounded pool for CPU-heavy closures. Cheap to clone (shared permits).
#[derive(Debug, Clone)]
pub struct CpuPool {
    permits: Arc<Semaphore>,
    size: usize,
}

/// A finished job: its value and how long it waited for a permit and ran.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuTiming {
    /// Time spent waiting for a permit.
    pub queued: Duration,
    /// Time spent running.
    pub ran: Duration,
}

impl CpuPool {
    /// A pool running at most `size` jobs at once (`size` 0 is taken as 1).
    pub fn new(size: usize) -> Self {
        let size = size.max(1);
        Self { permits: Arc::new(Semaphore::new(size)), size }
    }

    /// One job per available core.
    pub fn per_core() -> Self {
        Self::new(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
    }

    /// Largest number of jobs running at once.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Jobs that could start now without waiting.
    pub fn available(&self) -> usize {
        self.permits.available_permits()
    }

    /// Runs `job` on the blocking pool once a permit is free, and returns its value.
    pub async fn run<T, F>(&self, job: F) -> Result<T, CpuError>
    where
        F: FnOnce() -> T + Send + 'static,
        T: Send + 'static,
    {
        self.run_timed(job).await.map(|(value, _)| value)
    }

    /// As [`CpuPool::run`], with the time spent queued and running.
    pub async fn run_timed<T, F>(&self, job: F) -> Result<(T, CpuTiming), CpuError>
    where
        F: FnOnce() -> T + Send + 'static,
        T: Send + 'static,
    {
        let asked = Instant::now();
        let permit = self.permits.clone().acquire_owned().await.map_err(|_| CpuError::Closed)?;
        let queued = asked.elapsed();
        let span = tracing::Span::current();
        let handle = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let _entered = span.enter();
            let started = Instant::now();
            let value = job();
            (value, started.elapsed())
        });
        match handle.in_current_span().await {
            Ok((value, ran)) => Ok((value, CpuTiming { queued, ran })),
            Err(e) if e.is_panic() => {
                let payload = e.into_panic();
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic payload".to_owned());
                Err(CpuError::Panicked(message))
            }
            Err(_) => Err(CpuError::Closed),
        }
    }
}

/// Sets its flag when dropped: the job's future was dropped (its caller cancelled) or finished.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl CpuPool {
    /// As [`CpuPool::run_timed`], handing `job` a flag that turns true when this call's future is
    /// dropped (the stream that asked for the work is gone). A job that polls the flag (for
    /// example through `capsule_vision::budget`) stops early and frees its CPU for live work;
    /// one that does not runs to its end, as with [`CpuPool::run_timed`].
    pub async fn run_cancellable<T, F>(&self, job: F) -> Result<(T, CpuTiming), CpuError>
    where
        F: FnOnce(Arc<AtomicBool>) -> T + Send + 'static,
        T: Send + 'static,
    {
        let flag = Arc::new(AtomicBool::new(false));
        let _cancel = CancelOnDrop(flag.clone());
        self.run_timed(move || job(flag)).await
    }
}

impl Default for CpuPool {
    fn default() -> Self {
        Self::per_core()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use std::sync::atomic::AtomicUsize;

    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bounds_concurrency_and_reports_panics() {
        let pool = CpuPool::new(2);
        let running = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let mut jobs = Vec::new();
        for _ in 0..8 {
            let (pool, running, peak) = (pool.clone(), running.clone(), peak.clone());
            jobs.push(tokio::spawn(async move {
                pool.run(move || {
                    let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                    peak.fetch_max(now, Ordering::SeqCst);
                    std::thread::sleep(Duration::from_millis(5));
                    running.fetch_sub(1, Ordering::SeqCst);
                })
                .await
            }));
        }
        for job in jobs {
            job.await.unwrap().unwrap();
        }
        assert!(peak.load(Ordering::SeqCst) <= 2);
        let err = pool.run(|| -> u32 { panic!("boom") }).await.unwrap_err();
        assert_eq!(err, CpuError::Panicked("boom".into()));
        assert_eq!(pool.available(), 2);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_dropped_call_tells_its_running_job() {
        let pool = CpuPool::new(1);
        let (started_tx, started_rx) = std::sync::mpsc::channel();
        let (stopped_tx, stopped_rx) = std::sync::mpsc::channel();
        let call = {
            let pool = pool.clone();
            tokio::spawn(async move {
                pool.run_cancellable(move |flag| {
                    started_tx.send(()).unwrap();
                    // Polls the flag as a long computation would between its iterations.
                    for _ in 0..10_000 {
                        if flag.load(Ordering::Relaxed) {
                            stopped_tx.send(true).unwrap();
                            return;
                        }
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    stopped_tx.send(false).unwrap();
                })
                .await
            })
        };
        tokio::task::spawn_blocking(move || started_rx.recv().unwrap()).await.unwrap();
        call.abort();
        let stopped = tokio::task::spawn_blocking(move || stopped_rx.recv().unwrap()).await.unwrap();
        assert!(stopped, "the job ran to its end after its caller was gone");
    }
}
