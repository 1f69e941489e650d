//! A cloneable shutdown signal.

use tokio::sync::watch;

/// Fires once, when the server is asked to stop. Clones are cheap; long-lived stream tasks
/// `select!` on [`Shutdown::wait`] to end their streams (for example with `UNAVAILABLE`) so the
/// graceful drain finishes.
#[derive(Debug, Clone)]
pub struct Shutdown {
    /// `None`: a signal that never fires.
    rx: Option<watch::Receiver<bool>>,
}

/// The sending side, kept by the server.
#[derive(Debug)]
pub(crate) struct ShutdownTrigger {
    tx: watch::Sender<bool>,
}

impl Shutdown {
    pub(crate) fn new() -> (ShutdownTrigger, Shutdown) {
        let (tx, rx) = watch::channel(false);
        (ShutdownTrigger { tx }, Shutdown { rx: Some(rx) })
    }

    /// A signal that never fires (for handlers used outside a [`crate::GrpcServer`]).
    pub fn never() -> Self {
        Shutdown { rx: None }
    }

    /// Whether shutdown has been asked for.
    pub fn is_triggered(&self) -> bool {
        self.rx.as_ref().is_some_and(|rx| *rx.borrow())
    }

    /// Completes when shutdown is asked for (immediately if it already was).
    pub async fn wait(&self) {
        let Some(mut rx) = self.rx.clone() else {
            return std::future::pending().await;
        };
        // An error means the trigger is gone: the server is gone, so treat it as shutdown.
        let _ = rx.wait_for(|fired| *fired).await;
    }
}

impl ShutdownTrigger {
    pub(crate) fn fire(&self) {
        self.tx.send_replace(true);
    }
}

/// Completes on Ctrl-C (SIGINT) or SIGTERM (what `docker stop` and Kubernetes send): the
/// shutdown future every service binary passes to its server. If no handler can be installed
/// the future never completes (the process runs until killed).
pub async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    if tokio::signal::ctrl_c().await.is_err() {
        std::future::pending::<()>().await;
    }
}
