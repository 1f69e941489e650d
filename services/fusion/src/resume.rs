//! Session snapshots, so that a session survives the fusion replica it runs on (`--resume-dir`,
//! a directory shared by the replicas).
//!
//! Each session with resuming on gets a **resume token** (128 random bits, 32 hex digits) in
//! its response's initial metadata. At each keyframe the session hands a [`Snapshot`] of its
//! state to its writer task, which writes it (off the session's path, the newest one only when
//! the disk is slower than the keyframes) as `<key>.snap`, `key` the SHA-256 of the token (the
//! directory's names give no token away), atomically: a temporary file renamed over the
//! previous snapshot. A session holds an exclusive lock (`flock`) on `<key>.lock` while it runs,
//! so that it never runs twice: a resume while it is held is refused, and the kernel releases it
//! when the process dies (SIGKILL included).
//!
//! File format: the magic `CAPSNAP\0`, the format version (u32 LE, [`FORMAT_VERSION`]), the
//! payload's length (u32 LE), its SHA-256, then the payload, a [`Snapshot`] in protobuf. A file
//! with another magic, a bad length or checksum, or a payload that does not decode is corrupt;
//! one of a newer version is refused as such: never a panic.
//!
//! What a snapshot carries: the session's original `start` (camera, layouts, model version,
//! patient and procedure ids, recording choice), the authenticated identity it belongs to, the
//! model version it runs, the keyframe it was taken at and the last Hall sample answered (the
//! resume point), the two downstream anchors (the reference keyframe's frame, the sample whose
//! fit is the tracker's prior: what [`crate::service`]'s links replay on a new downstream
//! stream), and the fusion core's state ([`CoreSnapshot`]: the network's LSTM states and
//! anchor, the `magnetic-kalman` filter, magnetic poses waiting for the next keyframe, the
//! latest pose), and the magnetic localizer's own stream state (a `Track` checkpoint, so that
//! its self-calibration is carried too: [`Snapshot::magnetic_state`]).
//!
//! A session with a magnetic stream takes its snapshot at a keyframe in two steps: the parts of
//! the keyframe (its frame anchor) are kept, a `checkpoint` request is sent on the `Track`
//! stream, and the snapshot is completed and written when its reply arrives (after the answers
//! of every sample sent before it), with the core's state, the last sample answered and the
//! checkpoint as they are then: all three at the same point of the sample stream. The next
//! keyframe is not stepped before that reply. The field is new in format version 1 (protobuf:
//! a build before it ignores it and replays the anchor; a snapshot without it is resumed so).

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use capsule_proto::v1;
use prost::Message;
use sha2::{Digest, Sha256};
use tokio::sync::Notify;

use crate::metrics::FusionMetrics;

/// The snapshot format this build writes and the newest it reads.
pub const FORMAT_VERSION: u32 = 1;
const MAGIC: [u8; 8] = *b"CAPSNAP\0";
const HEADER_LEN: usize = 8 + 4 + 4 + 32;
/// Default time a snapshot is kept after the session's last keyframe, seconds.
pub const DEFAULT_RESUME_TTL_S: u64 = 3_600;
/// Default largest snapshot, bytes (the anchor frame is most of it: a JPEG frame; the rest is a
/// few kilobytes of states plus the magnetic poses waiting for a keyframe).
pub const DEFAULT_RESUME_MAX_BYTES: usize = 8 << 20;
/// Response metadata: the session's resume token.
pub const TOKEN_METADATA: &str = "capsule-resume-token";
/// Response metadata of a resumed session: frames at or before this sequence are ignored.
pub const AFTER_FRAME_METADATA: &str = "capsule-resumed-after-frame";
/// Response metadata of a resumed session: Hall samples at or before this sequence are ignored.
pub const AFTER_SAMPLE_METADATA: &str = "capsule-resumed-after-sample";

/// The network's state (`capsule_model::State`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct ModelState {
    #[prost(float, repeated, tag = "1")]
    pub pose: Vec<f32>,
    #[prost(float, repeated, tag = "2")]
    pub mag_h: Vec<f32>,
    #[prost(float, repeated, tag = "3")]
    pub mag_c: Vec<f32>,
    #[prost(float, repeated, tag = "4")]
    pub core_h: Vec<f32>,
    #[prost(float, repeated, tag = "5")]
    pub core_c: Vec<f32>,
    #[prost(float, repeated, tag = "6")]
    pub anchor: Vec<f32>,
}

/// The `magnetic-kalman` filter (`capsule_filter::KalmanCarry` and the session's clock).
#[derive(Clone, PartialEq, prost::Message)]
pub struct KalmanSnapshot {
    /// Whether the filter has an estimate (then `values` holds it).
    #[prost(bool, tag = "1")]
    pub has_state: bool,
    /// time, position (3), velocity (3), axis (3), axis rate (3), tangent basis (2 x 3), then
    /// the covariance (10 x 10, column-major).
    #[prost(double, repeated, tag = "2")]
    pub values: Vec<f64>,
    /// The camera rotation the roll continues from (w, x, y, z).
    #[prost(double, repeated, tag = "3")]
    pub camera_rotation: Vec<f64>,
    #[prost(uint32, tag = "4")]
    pub rejections: u32,
    /// Time of the latest fix applied, seconds.
    #[prost(double, optional, tag = "5")]
    pub last_s: Option<f64>,
    /// Whether the track has a filter at all (it starts at the first keyframe).
    #[prost(bool, tag = "6")]
    pub started: bool,
}

/// The fusion core of a session (`crate::session::SessionCore`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CoreSnapshot {
    #[prost(bool, tag = "1")]
    pub initialized: bool,
    /// The latest estimate's pose: position (3) then quaternion (w, x, y, z); empty for none.
    #[prost(double, repeated, tag = "2")]
    pub pose: Vec<f64>,
    #[prost(int32, tag = "3")]
    pub source: i32,
    /// Magnetic poses received and not applied yet, in order.
    #[prost(message, repeated, tag = "4")]
    pub pending: Vec<v1::MagneticPose>,
    #[prost(uint64, optional, tag = "5")]
    pub last_stepped_ns: Option<u64>,
    #[prost(message, optional, tag = "6")]
    pub latest_valid: Option<v1::MagneticPose>,
    #[prost(message, optional, tag = "7")]
    pub first_valid: Option<v1::MagneticPose>,
    #[prost(message, optional, tag = "8")]
    pub state: Option<ModelState>,
    #[prost(message, optional, tag = "9")]
    pub kalman: Option<KalmanSnapshot>,
    /// Whether the session's EKF (`<bundle>+ekf`, `ekf-vo`) had started: it is restarted at
    /// `pose` on resume (its covariance is not carried).
    #[prost(bool, tag = "10")]
    pub filter_started: bool,
}

/// A session's snapshot (see the module's documentation).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Snapshot {
    #[prost(message, optional, tag = "1")]
    pub start: Option<v1::SessionStart>,
    /// The authenticated identity the session belongs to (none without authentication).
    #[prost(string, optional, tag = "2")]
    pub identity: Option<String>,
    #[prost(string, tag = "3")]
    pub model_version: String,
    #[prost(uint64, tag = "4")]
    pub written_unix_ms: u64,
    /// The keyframe the snapshot was taken after (its frame's sequence number) and its time.
    #[prost(uint64, tag = "5")]
    pub after_frame: u64,
    #[prost(uint64, tag = "6")]
    pub keyframe_ns: u64,
    /// The last Hall sample answered, if any.
    #[prost(uint64, optional, tag = "7")]
    pub after_sample: Option<u64>,
    /// The reference keyframe's frame (the preprocessing stream's state).
    #[prost(message, optional, tag = "8")]
    pub frame_anchor: Option<v1::Frame>,
    /// The sample whose fit is the tracker's prior (the magnetic stream's state).
    #[prost(message, optional, tag = "9")]
    pub sample_anchor: Option<v1::HallSample>,
    #[prost(message, optional, tag = "10")]
    pub core: Option<CoreSnapshot>,
    /// How many times the session was resumed before this snapshot.
    #[prost(uint32, tag = "11")]
    pub resumes: u32,
    /// The session's last answers (estimates and in-band errors, at most [`RECENT_ANSWERS`]),
    /// oldest first, up to the snapshot's keyframe: a resumed stream repeats them first, so
    /// that none that was in flight when the replica died is lost.
    #[prost(message, repeated, tag = "12")]
    pub recent: Vec<v1::PoseEstimate>,
    /// The magnetic localizer's `Track` stream state right after `after_sample` (a checkpoint
    /// reply's `track_state`, self-calibration included): a resumed stream starts from it
    /// (`TrackStart.resume_state`) and continues exactly. Empty in snapshots of builds before
    /// it, or when no checkpoint could be taken: then `sample_anchor` is replayed (the
    /// tracker's prior only; the self-calibration starts again).
    #[prost(bytes = "vec", tag = "13")]
    pub magnetic_state: Vec<u8>,
}

/// Answers a snapshot repeats (see [`Snapshot::recent`]).
pub const RECENT_ANSWERS: usize = 128;

/// A resume token: 128 random bits.
#[derive(Clone, PartialEq, Eq)]
pub struct Token([u8; 16]);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never logged in full.
        f.write_str("Token(..)")
    }
}

impl Token {
    /// A fresh token from the operating system's random source.
    pub fn random() -> Result<Self, String> {
        let mut bytes = [0u8; 16];
        getrandom::getrandom(&mut bytes).map_err(|e| format!("no random source for a resume token: {e}"))?;
        Ok(Self(bytes))
    }

    /// A token as the client sends it (32 hex digits); `None` when it is not one.
    pub fn parse(text: &str) -> Option<Self> {
        let text = text.trim();
        if text.len() != 32 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
            return None;
        }
        let mut bytes = [0u8; 16];
        for (i, b) in bytes.iter_mut().enumerate() {
            *b = u8::from_str_radix(text.get(2 * i..2 * i + 2)?, 16).ok()?;
        }
        Some(Self(bytes))
    }

    /// The token as sent to the client.
    pub fn hex(&self) -> String {
        hex(&self.0)
    }

    /// The name of its files: the SHA-256 of the token.
    fn key(&self) -> String {
        hex(&Sha256::digest(self.0))
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Why a snapshot cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResumeError {
    /// No snapshot for the token (never issued here, ended cleanly, or removed).
    #[error(
        "no session to resume for this token in the resume directory (unknown, or the session ended cleanly, \
         or its snapshot expired and was removed): start a new session"
    )]
    NotFound,
    /// The snapshot is older than the TTL.
    #[error("the session's snapshot expired (older than {0} s, --resume-ttl-s) and was removed: start a new session")]
    Expired(u64),
    /// The session runs (or is being resumed) elsewhere.
    #[error(
        "the session is still running (or being resumed) on a fusion replica: it cannot run twice; end that \
         stream first (a replica that died releases it at once)"
    )]
    Busy,
    /// The file is damaged.
    #[error("the session's snapshot is corrupt ({0}); it cannot be resumed: start a new session")]
    Corrupt(String),
    /// The file was written by a newer build.
    #[error(
        "the session's snapshot has format version {0}, newer than this replica reads ({FORMAT_VERSION}): resume \
         on an up-to-date replica"
    )]
    NewerFormat(u32),
    /// The directory cannot be used.
    #[error("the resume directory cannot be used: {0}")]
    Io(String),
}

impl ResumeError {
    /// The gRPC code a resume refused for this gets.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::NotFound | Self::Expired(_) => tonic::Code::NotFound,
            Self::Busy => tonic::Code::AlreadyExists,
            Self::Corrupt(_) => tonic::Code::DataLoss,
            Self::NewerFormat(_) => tonic::Code::FailedPrecondition,
            Self::Io(_) => tonic::Code::Unavailable,
        }
    }

    /// The metric label.
    pub fn label(&self) -> &'static str {
        match self {
            Self::NotFound => "not_found",
            Self::Expired(_) => "expired",
            Self::Busy => "already_running",
            Self::Corrupt(_) => "corrupt",
            Self::NewerFormat(_) => "newer_format",
            Self::Io(_) => "io",
        }
    }
}

/// Encodes a snapshot in the file format.
pub fn encode(snapshot: &Snapshot) -> Vec<u8> {
    let payload = snapshot.encode_to_vec();
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&u32::try_from(payload.len()).unwrap_or(u32::MAX).to_le_bytes());
    out.extend_from_slice(&Sha256::digest(&payload));
    out.extend_from_slice(&payload);
    out
}

/// Decodes a file's bytes.
pub fn decode(bytes: &[u8]) -> Result<Snapshot, ResumeError> {
    let corrupt = |m: &str| ResumeError::Corrupt(m.to_string());
    if bytes.len() < HEADER_LEN {
        return Err(corrupt("shorter than its header"));
    }
    if bytes[..8] != MAGIC {
        return Err(corrupt("not a fusion session snapshot"));
    }
    let word = |at: usize| bytes.get(at..at + 4).and_then(|b| <[u8; 4]>::try_from(b).ok()).map(u32::from_le_bytes);
    let version = word(8).ok_or_else(|| corrupt("no version"))?;
    if version > FORMAT_VERSION {
        return Err(ResumeError::NewerFormat(version));
    }
    if version == 0 {
        return Err(corrupt("format version 0"));
    }
    let len = word(12).ok_or_else(|| corrupt("no length"))? as usize;
    let payload = &bytes[HEADER_LEN..];
    if payload.len() != len {
        return Err(corrupt(&format!("{} payload bytes where the header says {len}", payload.len())));
    }
    if Sha256::digest(payload).as_slice() != &bytes[16..HEADER_LEN] {
        return Err(corrupt("checksum mismatch"));
    }
    let snapshot = Snapshot::decode(payload).map_err(|e| corrupt(&format!("undecodable: {e}")))?;
    if snapshot.start.is_none() || snapshot.core.is_none() {
        return Err(corrupt("no start or no session state"));
    }
    Ok(snapshot)
}

/// The lock a running session holds on its token (released on drop, and by the kernel when
/// the process dies).
#[derive(Debug)]
pub struct Lease {
    file: File,
    key: String,
}

impl Drop for Lease {
    fn drop(&mut self) {
        let _ = self.file.unlock();
    }
}

/// The resume directory.
#[derive(Debug)]
pub struct ResumeStore {
    dir: PathBuf,
    ttl: Duration,
    max_bytes: usize,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX)).unwrap_or(0)
}

impl ResumeStore {
    /// The store in `dir` (created if missing).
    pub fn open(dir: &Path, ttl: Duration, max_bytes: usize) -> Result<Self, String> {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("cannot create the resume directory {}: {e}", dir.display()))?;
        Ok(Self { dir: dir.to_path_buf(), ttl, max_bytes: max_bytes.max(HEADER_LEN + 1) })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The TTL.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    fn snap_path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}.snap"))
    }

    fn lock_path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}.lock"))
    }

    /// The path of `token`'s snapshot (for tests and operators).
    pub fn snapshot_path(&self, token: &Token) -> PathBuf {
        self.snap_path(&token.key())
    }

    /// Takes the session's lock; [`ResumeError::Busy`] when another session holds it.
    pub fn lease(&self, token: &Token) -> Result<Lease, ResumeError> {
        let key = token.key();
        let path = self.lock_path(&key);
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| ResumeError::Io(format!("cannot open {}: {e}", path.display())))?;
        match file.try_lock() {
            Ok(()) => Ok(Lease { file, key }),
            Err(std::fs::TryLockError::WouldBlock) => Err(ResumeError::Busy),
            Err(std::fs::TryLockError::Error(e)) => {
                Err(ResumeError::Io(format!("cannot lock {}: {e}", path.display())))
            }
        }
    }

    /// Reads the snapshot of the session `lease` holds.
    pub fn read(&self, lease: &Lease) -> Result<Snapshot, ResumeError> {
        let path = self.snap_path(&lease.key);
        let file = match File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(ResumeError::NotFound),
            Err(e) => return Err(ResumeError::Io(format!("cannot read {}: {e}", path.display()))),
        };
        let meta = file.metadata().map_err(|e| ResumeError::Io(format!("cannot read {}: {e}", path.display())))?;
        let age = meta.modified().ok().and_then(|m| SystemTime::now().duration_since(m).ok()).unwrap_or_default();
        if age > self.ttl {
            let _ = std::fs::remove_file(&path);
            return Err(ResumeError::Expired(self.ttl.as_secs()));
        }
        if meta.len() > self.max_bytes as u64 {
            return Err(ResumeError::Corrupt(format!(
                "{} bytes, over the limit of {} (--resume-max-bytes)",
                meta.len(),
                self.max_bytes
            )));
        }
        let mut bytes = Vec::with_capacity(usize::try_from(meta.len()).unwrap_or(0));
        file.take(self.max_bytes as u64 + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| ResumeError::Io(format!("cannot read {}: {e}", path.display())))?;
        decode(&bytes)
    }

    /// Writes `bytes` (an encoded snapshot) as the session's snapshot: a temporary file renamed
    /// over the previous one. Not synced to the disk: a snapshot survives the process, and a
    /// torn one (a machine's crash) is refused as corrupt by its checksum.
    pub fn write(&self, lease: &Lease, bytes: &[u8]) -> Result<(), String> {
        if bytes.len() > self.max_bytes {
            return Err(format!("snapshot of {} bytes, over --resume-max-bytes {}", bytes.len(), self.max_bytes));
        }
        let path = self.snap_path(&lease.key);
        let tmp = self.dir.join(format!("{}.snap.tmp", lease.key));
        let write = || -> std::io::Result<()> {
            let mut f = File::create(&tmp)?;
            f.write_all(bytes)?;
            drop(f);
            std::fs::rename(&tmp, &path)
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            format!("cannot write {}: {e}", path.display())
        })
    }

    /// Whether the session `lease` holds has a snapshot.
    pub fn has_snapshot(&self, lease: &Lease) -> bool {
        self.snap_path(&lease.key).exists()
    }

    /// Removes the session's snapshot and lock file (a clean end), then releases the lock.
    pub fn remove(&self, lease: Lease) {
        let _ = std::fs::remove_file(self.snap_path(&lease.key));
        let _ = std::fs::remove_file(self.lock_path(&lease.key));
        drop(lease);
    }

    /// Removes snapshots older than the TTL whose session is not running, leftover temporary
    /// files, and lock files without a snapshot; returns the number of snapshots removed.
    pub fn sweep(&self) -> usize {
        let Ok(entries) = std::fs::read_dir(&self.dir) else { return 0 };
        let old = |p: &Path| {
            std::fs::metadata(p)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|m| SystemTime::now().duration_since(m).ok())
                .is_some_and(|age| age > self.ttl)
        };
        let mut removed = 0;
        for entry in entries.flatten() {
            let path = entry.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_string) else { continue };
            let key_of = |suffix: &str| {
                name.strip_suffix(suffix)
                    .filter(|k| k.len() == 64 && k.bytes().all(|b| b.is_ascii_hexdigit()))
                    .map(str::to_string)
            };
            if let Some(key) = key_of(".snap") {
                if !old(&path) {
                    continue;
                }
                let lock = self.lock_path(&key);
                let Ok(file) = OpenOptions::new().create(true).truncate(false).write(true).open(&lock) else {
                    continue;
                };
                if file.try_lock().is_ok() {
                    if std::fs::remove_file(&path).is_ok() {
                        removed += 1;
                    }
                    let _ = std::fs::remove_file(&lock);
                    let _ = file.unlock();
                }
            } else if key_of(".snap.tmp").is_some() && old(&path) {
                let _ = std::fs::remove_file(&path);
            } else if let Some(key) = key_of(".lock")
                && old(&path)
                && !self.snap_path(&key).exists()
                && let Ok(file) = OpenOptions::new().write(true).open(&path)
                && file.try_lock().is_ok()
            {
                let _ = std::fs::remove_file(&path);
                let _ = file.unlock();
            }
        }
        removed
    }

    /// Removes expired snapshots every `interval` until `stop` resolves.
    pub async fn sweep_every(
        self: Arc<Self>,
        interval: Duration,
        metrics: FusionMetrics,
        stop: impl std::future::Future<Output = ()>,
    ) {
        let mut stop = std::pin::pin!(stop);
        loop {
            let store = self.clone();
            if let Ok(n) = tokio::task::spawn_blocking(move || store.sweep()).await
                && n > 0
            {
                metrics.resume_expired.add(n as u64);
                tracing::info!(removed = n, "expired session snapshots removed");
            }
            tokio::select! {
                () = &mut stop => return,
                () = tokio::time::sleep(interval) => {}
            }
        }
    }
}

/// The newest snapshot waiting to be written, shared by a session and its writer task.
#[derive(Debug, Default)]
struct Slot {
    latest: Mutex<Option<Snapshot>>,
    notify: Notify,
    closed: AtomicBool,
}

/// A session's snapshot writer: [`Writer::offer`] at each keyframe; the task writes the newest
/// snapshot offered (older ones not written yet are dropped).
#[derive(Debug)]
pub struct Writer {
    slot: Arc<Slot>,
    task: tokio::task::JoinHandle<Option<Lease>>,
}

impl Writer {
    /// Starts the writer of the session holding `lease`.
    pub fn start(store: Arc<ResumeStore>, lease: Lease, metrics: FusionMetrics) -> Self {
        let slot = Arc::new(Slot::default());
        let task = tokio::spawn(write_loop(store, lease, slot.clone(), metrics));
        Self { slot, task }
    }

    /// Offers the session's snapshot now (cheap: the encoding and the disk are the task's).
    pub fn offer(&self, mut snapshot: Snapshot) {
        snapshot.written_unix_ms = now_ms();
        *self.slot.latest.lock().unwrap_or_else(PoisonError::into_inner) = Some(snapshot);
        self.slot.notify.notify_one();
    }

    /// Writes what is waiting, then gives the lease back (`None` if the writer failed: the
    /// lock is then released already).
    pub async fn finish(self) -> Option<Lease> {
        self.slot.closed.store(true, Ordering::Release);
        self.slot.notify.notify_one();
        self.task.await.ok().flatten()
    }
}

async fn write_loop(store: Arc<ResumeStore>, lease: Lease, slot: Arc<Slot>, metrics: FusionMetrics) -> Option<Lease> {
    let mut lease = lease;
    let mut warned = false;
    loop {
        let next = slot.latest.lock().unwrap_or_else(PoisonError::into_inner).take();
        let Some(snapshot) = next else {
            if slot.closed.load(Ordering::Acquire) {
                return Some(lease);
            }
            slot.notify.notified().await;
            continue;
        };
        let s = store.clone();
        let (back, written) = tokio::task::spawn_blocking(move || {
            let bytes = encode(&snapshot);
            let r = s.write(&lease, &bytes).map(|()| bytes.len());
            (lease, r)
        })
        .await
        .ok()?;
        lease = back;
        match written {
            Ok(n) => {
                metrics.resume_snapshots.inc();
                metrics.resume_snapshot_bytes.add(n as u64);
            }
            Err(why) => {
                metrics.resume_snapshot_errors.inc();
                if !warned {
                    // Once per session: the session goes on, it just cannot be resumed as far.
                    tracing::warn!(error = %why, "session snapshot not written");
                    warned = true;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("fusion-resume-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn snapshot() -> Snapshot {
        Snapshot {
            start: Some(v1::SessionStart { session_id: "s".into(), ..Default::default() }),
            model_version: "magnetic-kalman".into(),
            after_frame: 41,
            after_sample: Some(400),
            core: Some(CoreSnapshot {
                initialized: true,
                pose: vec![0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn tokens_are_random_hex_and_parse_back() {
        let a = Token::random().unwrap();
        let b = Token::random().unwrap();
        assert_ne!(a, b);
        assert_eq!(a.hex().len(), 32);
        assert_eq!(Token::parse(&a.hex()), Some(a.clone()));
        assert_eq!(Token::parse(&a.hex().to_uppercase()), Some(a.clone()));
        for bad in ["", "xyz", &"g".repeat(32), &"a".repeat(31), &"a".repeat(33), "ééééééééééééééééééééééééééééééé"]
        {
            assert!(Token::parse(bad).is_none(), "{bad:?}");
        }
        assert_eq!(format!("{a:?}"), "Token(..)");
        assert_eq!(a.key().len(), 64);
    }

    #[test]
    fn the_format_round_trips_and_refuses_damage_and_newer_versions() {
        let s = snapshot();
        let bytes = encode(&s);
        assert_eq!(decode(&bytes).unwrap(), s);
        // Every single-byte change, every truncation: refused, never a panic.
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            let e = decode(&b).unwrap_err();
            if (8..12).contains(&i) && u32::from_le_bytes(b[8..12].try_into().unwrap()) > FORMAT_VERSION {
                assert_eq!(e, ResumeError::NewerFormat(u32::from_le_bytes(b[8..12].try_into().unwrap())));
            } else {
                assert!(matches!(e, ResumeError::Corrupt(_)), "byte {i}: {e:?}");
            }
            assert!(decode(&bytes[..i]).is_err());
        }
        let mut newer = bytes.clone();
        newer[8..12].copy_from_slice(&2u32.to_le_bytes());
        assert_eq!(decode(&newer).unwrap_err(), ResumeError::NewerFormat(2));
        assert_eq!(ResumeError::NewerFormat(2).code(), tonic::Code::FailedPrecondition);
        assert_eq!(ResumeError::Corrupt(String::new()).code(), tonic::Code::DataLoss);
    }

    #[test]
    fn a_session_is_locked_while_it_runs_and_its_files_go_at_a_clean_end() {
        let dir = scratch("lock");
        let store = ResumeStore::open(&dir, Duration::from_secs(60), 1 << 20).unwrap();
        let token = Token::random().unwrap();
        let lease = store.lease(&token).unwrap();
        assert_eq!(store.lease(&token).unwrap_err(), ResumeError::Busy);
        assert_eq!(store.read(&lease).unwrap_err(), ResumeError::NotFound);
        store.write(&lease, &encode(&snapshot())).unwrap();
        assert_eq!(store.read(&lease).unwrap(), snapshot());
        // Too large for the limit: not written, the previous one stays.
        assert!(store.write(&lease, &vec![0u8; 2 << 20]).is_err());
        assert_eq!(store.read(&lease).unwrap(), snapshot());
        drop(lease);
        let lease = store.lease(&token).unwrap();
        assert!(store.snapshot_path(&token).exists());
        store.remove(lease);
        assert!(!store.snapshot_path(&token).exists());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn expired_snapshots_are_refused_and_swept_unless_their_session_runs() {
        let dir = scratch("sweep");
        let store = ResumeStore::open(&dir, Duration::ZERO, 1 << 20).unwrap();
        let (running, idle) = (Token::random().unwrap(), Token::random().unwrap());
        let held = store.lease(&running).unwrap();
        store.write(&held, &encode(&snapshot())).unwrap();
        let lease = store.lease(&idle).unwrap();
        store.write(&lease, &encode(&snapshot())).unwrap();
        drop(lease);
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(store.sweep(), 1);
        assert!(store.snapshot_path(&running).exists() && !store.snapshot_path(&idle).exists());
        assert_eq!(store.read(&held).unwrap_err(), ResumeError::Expired(0));
        drop(held);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
