//! Hot reload of the files a running server trusts: certificates, keys, token files, JWT keys.
//!
//! A [`Reloadable`] value is read once at start (an error there stops the server) and then
//! re-read whenever the files it came from change: every `--reload-interval-ms` the watcher
//! hashes the files' contents (not their times: a Kubernetes Secret volume swaps a symlink, and
//! an editor may keep the time) and, on a change, builds the value again. A new value that fails
//! to build (a certificate without its key yet, a typo in a token file) is logged and the old
//! one stays in force, so a half-finished rotation never locks clients out; the next change is
//! tried again. Calls already running keep what they started with; connections already open keep
//! their TLS session.

use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::Duration;

use sha2::{Digest, Sha256};

/// A value built from files, swapped whole when the files change.
pub struct Reloadable<T> {
    current: Arc<RwLock<Arc<T>>>,
}

impl<T> Clone for Reloadable<T> {
    fn clone(&self) -> Self {
        Self { current: self.current.clone() }
    }
}

impl<T: std::fmt::Debug> std::fmt::Debug for Reloadable<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("Reloadable").field(&self.get()).finish()
    }
}

impl<T> Reloadable<T> {
    /// A value that never changes (tests, configs built in code).
    pub fn fixed(value: T) -> Self {
        Self { current: Arc::new(RwLock::new(Arc::new(value))) }
    }

    /// The value in force now.
    pub fn get(&self) -> Arc<T> {
        match self.current.read() {
            Ok(g) => g.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    fn set(&self, value: T) {
        let value = Arc::new(value);
        match self.current.write() {
            Ok(mut g) => *g = value,
            Err(poisoned) => *poisoned.into_inner() = value,
        }
    }
}

/// The contents' hash of `paths` (a missing file hashes as its error, so its return is a change).
pub fn fingerprint(paths: &[PathBuf]) -> [u8; 32] {
    let mut h = Sha256::new();
    for p in paths {
        h.update(p.as_os_str().as_encoded_bytes());
        match std::fs::read(p) {
            Ok(bytes) => {
                h.update([1u8]);
                h.update((bytes.len() as u64).to_le_bytes());
                h.update(&bytes);
            }
            Err(e) => {
                h.update([0u8]);
                h.update(e.kind().to_string().as_bytes());
            }
        }
    }
    h.finalize().into()
}

impl<T: Send + Sync + 'static> Reloadable<T> {
    /// Builds the value from `paths` with `build`, and (when `interval` is set) spawns the
    /// watcher that rebuilds it on every change until `stop` resolves. `what` names it in logs.
    pub fn watch<F, S>(
        what: &'static str,
        paths: Vec<PathBuf>,
        interval: Option<Duration>,
        build: F,
        stop: S,
    ) -> Result<Self, String>
    where
        F: Fn() -> Result<T, String> + Send + Sync + 'static,
        S: std::future::Future<Output = ()> + Send + 'static,
    {
        let mut seen = fingerprint(&paths);
        let this = Self::fixed(build()?);
        let Some(interval) = interval else { return Ok(this) };
        let build = Arc::new(build);
        let handle = this.clone();
        tokio::spawn(async move {
            tokio::pin!(stop);
            let mut tick = tokio::time::interval(interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            tick.tick().await;
            loop {
                tokio::select! {
                    () = &mut stop => return,
                    _ = tick.tick() => {}
                }
                let paths_now = paths.clone();
                let Ok(now) = tokio::task::spawn_blocking(move || fingerprint(&paths_now)).await else { continue };
                if now == seen {
                    continue;
                }
                seen = now;
                // Reading and parsing files (a TLS configuration, a token file) is blocking work.
                let rebuild = build.clone();
                let Ok(built) = tokio::task::spawn_blocking(move || rebuild()).await else { continue };
                match built {
                    Ok(value) => {
                        handle.set(value);
                        tracing::info!(what, "reloaded: the changed files are in force");
                    }
                    Err(e) => {
                        tracing::warn!(what, error = %e, "reload failed: the previous version stays in force")
                    }
                }
            }
        });
        Ok(this)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[tokio::test]
    async fn a_changed_file_is_picked_up_and_a_broken_one_keeps_the_old_value() {
        let dir = std::env::temp_dir().join(format!("capsule-reload-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("n.txt");
        std::fs::write(&file, "1").unwrap();
        let f = file.clone();
        let build = move || {
            let text = std::fs::read_to_string(&f).map_err(|e| e.to_string())?;
            text.trim().parse::<u32>().map_err(|e| e.to_string())
        };
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let value = Reloadable::watch("n", vec![file.clone()], Some(Duration::from_millis(20)), build, async {
            let _ = rx.await;
        })
        .unwrap();
        assert_eq!(*value.get(), 1);
        let wait_for = |want: u32| {
            let value = value.clone();
            async move {
                for _ in 0..200 {
                    if *value.get() == want {
                        return true;
                    }
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                false
            }
        };
        std::fs::write(&file, "2").unwrap();
        assert!(wait_for(2).await, "the change was not picked up");
        std::fs::write(&file, "not a number").unwrap();
        tokio::time::sleep(Duration::from_millis(150)).await;
        assert_eq!(*value.get(), 2, "a broken file must not replace a good value");
        std::fs::write(&file, "3").unwrap();
        assert!(wait_for(3).await, "the fixed file was not picked up");
        let _ = tx.send(());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
