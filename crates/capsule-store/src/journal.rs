//! The journal: sessions' writes to the store, off their hot path.
//!
//! A session hands its start, each estimate and its end to [`Journal`] without waiting
//! (`try_send` into a bounded queue); one task takes them in order into a **spool** and writes
//! them in batches, one transaction a batch. When the database is slow, the spool grows; when
//! it is down (or locked), the batch fails, stays at the head of the spool and is retried with
//! a backoff (100 ms doubling to 5 s) while new writes keep arriving, so a running session
//! never waits on the database, and the store is complete once it answers again (every write
//! is idempotent: a retried batch conflicts with nothing).
//!
//! Bounds: the queue holds [`JournalConfig::queue`] writes and the spool
//! [`JournalConfig::spool`]; past them, estimates are dropped and counted
//! ([`JournalStats::dropped`]); session starts and ends are always kept (there are few).

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use crate::{Estimate, SessionInfo, Status, Store, StoreError, db};

/// Default capacity of the journal's queue (writes not yet taken by its task).
pub const DEFAULT_QUEUE: usize = 65_536;
/// Default largest number of writes held while the database is slow or down: about an hour of
/// 8 sessions' keyframes at 8 a second, some 40 MB.
pub const DEFAULT_SPOOL: usize = 250_000;
/// Default writes per transaction.
pub const DEFAULT_BATCH: usize = 512;
const RETRY_MIN: Duration = Duration::from_millis(100);
const RETRY_MAX: Duration = Duration::from_secs(5);
/// Writes left in the spool at shutdown are retried this many times before they are given up.
const SHUTDOWN_ATTEMPTS: u32 = 5;

/// The journal's bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JournalConfig {
    pub queue: usize,
    pub spool: usize,
    pub batch: usize,
}

impl Default for JournalConfig {
    fn default() -> Self {
        Self { queue: DEFAULT_QUEUE, spool: DEFAULT_SPOOL, batch: DEFAULT_BATCH }
    }
}

/// What the journal did, for metrics and tests.
#[derive(Debug, Default)]
pub struct JournalStats {
    /// Writes committed.
    pub written: AtomicU64,
    /// Estimates dropped because the queue or the spool was full.
    pub dropped: AtomicU64,
    /// Batches the database refused (each retried).
    pub failures: AtomicU64,
    /// Writes waiting (queue and spool).
    pub pending: AtomicU64,
}

enum Op {
    Start(Box<SessionInfo>),
    Estimate { uid: Arc<str>, estimate: Estimate },
    End { uid: Arc<str>, ended_ns: i64, status: Status, message: Option<String> },
    Flush(oneshot::Sender<()>),
}

/// The sending side; cheap to clone. The task ends (after writing what it holds) when every
/// clone is dropped.
#[derive(Debug, Clone)]
pub struct Journal {
    tx: mpsc::Sender<Op>,
    stats: Arc<JournalStats>,
}

impl std::fmt::Debug for Op {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Op::Start(s) => write!(f, "Start({})", s.uid),
            Op::Estimate { uid, estimate } => write!(f, "Estimate({uid}, {})", estimate.sequence),
            Op::End { uid, status, .. } => write!(f, "End({uid}, {status})"),
            Op::Flush(_) => f.write_str("Flush"),
        }
    }
}

impl Journal {
    /// Starts the journal's task on the current tokio runtime.
    pub fn start(store: Store, config: JournalConfig) -> (Self, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(config.queue.max(1));
        let stats = Arc::new(JournalStats::default());
        let task = tokio::spawn(run(store, config, rx, stats.clone()));
        (Self { tx, stats }, task)
    }

    /// The counters.
    pub fn stats(&self) -> &Arc<JournalStats> {
        &self.stats
    }

    fn push(&self, op: Op, droppable: bool) {
        self.stats.pending.fetch_add(1, Ordering::Relaxed);
        let result = if droppable {
            self.tx.try_send(op).map_err(|e| matches!(e, mpsc::error::TrySendError::Full(_)))
        } else {
            // A start or an end is never dropped: when the queue is full, a task waits for room
            // (the session does not).
            match self.tx.try_send(op) {
                Ok(()) => Ok(()),
                Err(mpsc::error::TrySendError::Full(op)) => {
                    let tx = self.tx.clone();
                    tokio::spawn(async move {
                        let _ = tx.send(op).await;
                    });
                    Ok(())
                }
                Err(mpsc::error::TrySendError::Closed(_)) => Err(false),
            }
        };
        if let Err(full) = result {
            self.stats.pending.fetch_sub(1, Ordering::Relaxed);
            if full {
                self.stats.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// A session started.
    pub fn started(&self, session: SessionInfo) {
        self.push(Op::Start(Box::new(session)), false);
    }

    /// A session sent `estimate`.
    pub fn estimate(&self, uid: &Arc<str>, estimate: Estimate) {
        self.push(Op::Estimate { uid: uid.clone(), estimate }, true);
    }

    /// A session ended.
    pub fn ended(&self, uid: &Arc<str>, ended_ns: i64, status: Status, message: Option<String>) {
        self.push(Op::End { uid: uid.clone(), ended_ns, status, message }, false);
    }

    /// Waits until every write handed over before this call is committed; false if the
    /// journal stopped first. While the database is down this waits for it.
    pub async fn flush(&self) -> bool {
        let (tx, rx) = oneshot::channel();
        if self.tx.send(Op::Flush(tx)).await.is_err() {
            return false;
        }
        rx.await.is_ok()
    }
}

async fn run(store: Store, config: JournalConfig, mut rx: mpsc::Receiver<Op>, stats: Arc<JournalStats>) {
    let mut spool: VecDeque<Op> = VecDeque::new();
    let mut backoff = RETRY_MIN;
    let mut open = true;
    let mut shutdown_attempts = 0;
    let mut last_report: Option<Instant> = None;
    let take = |op: Op, spool: &mut VecDeque<Op>| {
        if spool.len() >= config.spool && matches!(op, Op::Estimate { .. }) {
            stats.dropped.fetch_add(1, Ordering::Relaxed);
            stats.pending.fetch_sub(1, Ordering::Relaxed);
        } else {
            spool.push_back(op);
        }
    };
    loop {
        if spool.is_empty() {
            if !open {
                return;
            }
            match rx.recv().await {
                Some(op) => take(op, &mut spool),
                None => return,
            }
        }
        while let Ok(op) = rx.try_recv() {
            take(op, &mut spool);
        }
        // Flushes at the head are answered: everything before them is written.
        while matches!(spool.front(), Some(Op::Flush(_))) {
            if let Some(Op::Flush(done)) = spool.pop_front() {
                let _ = done.send(());
            }
        }
        let n = spool.iter().take(config.batch.max(1)).take_while(|op| !matches!(op, Op::Flush(_))).count();
        if n == 0 {
            continue;
        }
        match write(&store, spool.range(..n)).await {
            Ok(()) => {
                spool.drain(..n);
                stats.written.fetch_add(n as u64, Ordering::Relaxed);
                stats.pending.fetch_sub(n as u64, Ordering::Relaxed);
                if last_report.is_some() {
                    tracing::info!(spooled = spool.len(), "session store answers again; catching up");
                    last_report = None;
                }
                backoff = RETRY_MIN;
            }
            Err(e) => {
                stats.failures.fetch_add(1, Ordering::Relaxed);
                if last_report.is_none_or(|t| t.elapsed() > Duration::from_secs(30)) {
                    tracing::warn!(error = %e, spooled = spool.len(), "session store write failed; retrying (sessions go on)");
                    last_report = Some(Instant::now());
                }
                if !open {
                    shutdown_attempts += 1;
                    if shutdown_attempts >= SHUTDOWN_ATTEMPTS {
                        tracing::error!(lost = spool.len(), error = %e, "session store unreachable at shutdown; writes lost");
                        return;
                    }
                }
                // Wait out the backoff, taking new writes meanwhile.
                let sleep = tokio::time::sleep(backoff);
                tokio::pin!(sleep);
                while open {
                    tokio::select! {
                        () = &mut sleep => break,
                        op = rx.recv() => match op {
                            Some(op) => take(op, &mut spool),
                            None => open = false,
                        },
                    }
                }
                if !open {
                    sleep.await;
                }
                backoff = (backoff * 2).min(RETRY_MAX);
            }
        }
        if open && rx.is_closed() && rx.is_empty() {
            open = false;
        }
    }
}

async fn write<'a>(store: &Store, ops: impl Iterator<Item = &'a Op>) -> Result<(), StoreError> {
    let mut tx = store.pool().begin().await.map_err(db("starting a write"))?;
    for op in ops {
        match op {
            Op::Start(s) => crate::insert_session(&mut tx, s).await?,
            Op::Estimate { uid, estimate } => crate::insert_estimate(&mut tx, uid, estimate).await?,
            Op::End { uid, ended_ns, status, message } => {
                crate::finish_session(&mut tx, uid, *ended_ns, *status, message.as_deref()).await?;
            }
            Op::Flush(_) => {}
        }
    }
    tx.commit().await.map_err(db("committing a write"))?;
    Ok(())
}
