//! Recording a session (inputs and estimates) as MCAP with `capsule_record::SessionWriter`.
//!
//! Writing happens on the blocking pool, one task per recorded session, fed by a bounded queue
//! (a slow disk slows the session down rather than filling memory). The writer closes its chunk
//! and flushes at least every `flush_interval` (at most a second), so an abrupt stop of the
//! process loses at most the last interval: `SessionReader` reads every flushed message of an
//! unfinished file. The file format is in time order: estimates are logged at their timestamp or
//! the last time written, whichever is later (keeping their own timestamp inside); a frame or
//! sample whose timestamp goes back in time (answered in-band) is recorded with the last time
//! written as its timestamp. A file is never shared: `<session_id>.mcap` is created exclusively, and when it
//! exists (an earlier or concurrent session with the same id) the name gets a suffix
//! `<session_id>-1.mcap`, `-2`, ... .
//!
//! Durability policy: every flush (at most `flush_interval`, 1 s by default) hands the closed
//! chunk to the operating system, which is what survives a crash or `kill -9` of the process
//! (tested with a separate fusion process in `crates/capsule-cli/tests/faults.rs`); a finished
//! recording is `fsync`ed with its directory entry, so it also survives a power loss. An
//! unfinished recording is not `fsync`ed while it grows (that would put the disk's latency on
//! the session's path): after a power loss mid-session, what the kernel had not written back
//! yet is lost (on Linux at most `vm.dirty_expire_centisecs`, 30 s by default). A write that
//! fails (disk full) stops the recording with an in-band error on the session, which goes on, and
//! the service log names the operating system's reason (tested on a 256 KiB tmpfs in
//! `crates/capsule-cli/tests/faults.rs`).

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_record::{SessionHeader, SessionWriter};
use tokio::sync::mpsc;

/// Largest suffix tried for a session id whose file exists.
const MAX_SUFFIX: u32 = 10_000;

/// One message for the recording.
#[derive(Debug)]
pub enum RecordItem {
    Frame(v1::Frame),
    Hall(v1::HallSample),
    Estimate(Box<v1::PoseEstimate>),
}

/// The sending side of a session's recording.
#[derive(Debug)]
pub struct Recorder {
    tx: mpsc::Sender<RecordItem>,
    path: PathBuf,
    task: tokio::task::JoinHandle<Result<u64, String>>,
}

/// Creates `dir/<id>.mcap`, or `dir/<id>-N.mcap` for the first free N, exclusively.
fn create_exclusive(dir: &Path, id: &str) -> Result<(std::fs::File, PathBuf), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create the data directory {}: {e}", dir.display()))?;
    for n in 0..=MAX_SUFFIX {
        let name = if n == 0 { format!("{id}.mcap") } else { format!("{id}-{n}.mcap") };
        let path = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(f) => return Ok((f, path)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(format!("cannot create {}: {e}", path.display())),
        }
    }
    Err(format!("{MAX_SUFFIX} recordings named {id} already exist in {}; choose another session_id", dir.display()))
}

/// `fsync` of a file and of the directory holding it (its new entry).
fn sync(path: &Path) -> std::io::Result<()> {
    std::fs::File::open(path)?.sync_all()?;
    if let Some(dir) = path.parent() {
        // A directory opened for reading can be synced on Unix; elsewhere this is a no-op error.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// The recording's header: the session's description and who wrote it.
pub fn header(start: &v1::SessionStart, model_version: &str) -> SessionHeader {
    let mut metadata = BTreeMap::new();
    metadata.insert("session_id".to_string(), start.session_id.clone());
    metadata.insert("model_version".to_string(), model_version.to_string());
    metadata.insert("recorder".to_string(), format!("capsule-fusion-service {}", env!("CARGO_PKG_VERSION")));
    let started = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos();
    metadata.insert("started_unix_ns".to_string(), started.to_string());
    SessionHeader {
        camera: start.camera.clone().unwrap_or_default(),
        sensor_layout: start.sensor_layout.clone().unwrap_or_default(),
        coil_layout: start.coil_layout.clone().unwrap_or_default(),
        magnet: start.magnet.unwrap_or_default(),
        metadata,
    }
}

impl Recorder {
    /// Opens the session's file (on the blocking pool) and starts its writer task.
    pub async fn start(
        dir: PathBuf,
        id: String,
        header: SessionHeader,
        queue: usize,
        flush_interval: Duration,
    ) -> Result<Self, String> {
        let opened = tokio::task::spawn_blocking(move || {
            let (file, path) = create_exclusive(&dir, &id)?;
            let writer = SessionWriter::new(BufWriter::with_capacity(1 << 20, file), &header)
                .map_err(|e| format!("cannot start the recording {}: {e}", path.display()))?;
            Ok::<_, String>((writer, path))
        })
        .await
        .map_err(|e| format!("opening the recording failed: {e}"))??;
        let (mut writer, path) = opened;
        let (tx, mut rx) = mpsc::channel::<RecordItem>(queue.max(1));
        let shown = path.display().to_string();
        let sync_path = path.clone();
        let handle = tokio::runtime::Handle::current();
        let task = tokio::task::spawn_blocking(move || {
            let mut written = 0u64;
            let mut dirty = false;
            let mut last_flush = Instant::now();
            let fail = |e: capsule_record::RecordError| format!("recording {shown} failed: {e}");
            loop {
                let wait = flush_interval.saturating_sub(last_flush.elapsed());
                let next = handle.block_on(async { tokio::time::timeout(wait, rx.recv()).await });
                match next {
                    Ok(Some(item)) => {
                        let log_time = |ts: u64, w: &SessionWriter<_>| ts.max(w.last_log_time());
                        let result = match &item {
                            RecordItem::Frame(f) => {
                                if f.timestamp_ns < writer.last_log_time() {
                                    // A frame going back in time is recorded at the last time.
                                    let mut f = f.clone();
                                    f.timestamp_ns = writer.last_log_time();
                                    writer.write_frame(&f)
                                } else {
                                    writer.write_frame(f)
                                }
                            }
                            RecordItem::Hall(s) => {
                                if s.timestamp_ns < writer.last_log_time() {
                                    let mut s = s.clone();
                                    s.timestamp_ns = writer.last_log_time();
                                    writer.write_hall(&s)
                                } else {
                                    writer.write_hall(s)
                                }
                            }
                            RecordItem::Estimate(e) => {
                                let t = log_time(e.timestamp_ns, &writer);
                                writer.write_estimate(e, t)
                            }
                        };
                        match result {
                            Ok(()) => {
                                written += 1;
                                dirty = true;
                            }
                            // A frame the file format cannot hold (an unknown encoding, a raw
                            // frame whose size does not match) was answered in-band already.
                            Err(capsule_record::RecordError::Invalid(_)) => {}
                            Err(e) => return Err(fail(e)),
                        }
                    }
                    Ok(None) => break,
                    Err(_) => {}
                }
                if dirty && last_flush.elapsed() >= flush_interval {
                    writer.flush().map_err(fail)?;
                    dirty = false;
                    last_flush = Instant::now();
                } else if !dirty {
                    last_flush = Instant::now();
                }
            }
            writer.finish().map_err(fail)?;
            // A finished recording is made durable (file and its directory entry); see the module
            // documentation for the policy.
            sync(&sync_path).map_err(|e| format!("recording {shown}: cannot sync it to disk: {e}"))?;
            Ok(written)
        });
        Ok(Self { tx, path, task })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Queues one message, waiting while the queue is full. An error means the writer stopped
    /// (see [`Recorder::finish`] for why).
    pub async fn record(&self, item: RecordItem) -> Result<(), ()> {
        self.tx.send(item).await.map_err(|_| ())
    }

    /// Ends the recording (summary and footer) and returns the messages written.
    pub async fn finish(self) -> Result<u64, String> {
        drop(self.tx);
        match self.task.await {
            Ok(r) => r,
            Err(e) => Err(format!("the recording task failed: {e}")),
        }
    }

    /// Why the writer stopped, once it has (for a failed `record`).
    pub async fn failure(self) -> String {
        match self.finish().await {
            Ok(_) => "the recording stopped".into(),
            Err(e) => e,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn names_are_exclusive() {
        let dir = std::env::temp_dir().join(format!("fusion-recorder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (_, a) = create_exclusive(&dir, "s").unwrap();
        let (_, b) = create_exclusive(&dir, "s").unwrap();
        let (_, c) = create_exclusive(&dir, "s").unwrap();
        assert_eq!(a.file_name().unwrap(), "s.mcap");
        assert_eq!(b.file_name().unwrap(), "s-1.mcap");
        assert_eq!(c.file_name().unwrap(), "s-2.mcap");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
