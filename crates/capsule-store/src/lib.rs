//! The session store: what a hospital system needs to find, follow, export and audit the
//! localization of a capsule examination after (or while) it runs.
//!
//! Every fusion session is a row (ids, the patient and procedure identifiers its client gave,
//! the camera, the model version, start and end, status, the recording's path), every estimate
//! it sent a row (sequence, time, pose, source, the magnetic position used), and every read,
//! export and delete of a session an audit row (identity, time, action). One code path serves
//! SQLite (embedded, the default: `sqlite://<data_dir>/sessions.db`) and PostgreSQL (a
//! deployment with several fusion replicas) through sqlx's `Any` driver; the schema is created
//! and upgraded by versioned migrations ([`schema`]) written in SQL both accept.
//!
//! | module | owns |
//! | --- | --- |
//! | [`schema`] | the migrations and the version table |
//! | [`journal`] | the writer off the session's hot path: bounded queue, batches, a spool that rides out a slow or stopped database |
//! | [`export`] | TUM and CSV trajectories, the HL7 FHIR R4 Bundle |
//! | [`pgtest`] | a throwaway PostgreSQL server for tests |
//!
//! Patient and procedure identifiers are data, never log fields: nothing in this crate logs
//! them, and [`SessionInfo`]'s `Debug` leaves them out.

pub mod export;
pub mod journal;
pub mod pgtest;
pub mod schema;

use std::fmt;
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Row};

pub use journal::{Journal, JournalConfig, JournalStats};

/// What went wrong in the store; the message names the operation and the database's cause.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The URL is not one the store serves.
    #[error("session store URL {url:?}: {detail}")]
    Url { url: String, detail: String },
    /// The database refused or failed an operation.
    #[error("session store: {what}: {source}")]
    Database {
        what: &'static str,
        #[source]
        source: sqlx::Error,
    },
    /// A row the database returned does not hold what the schema says.
    #[error("session store: a stored {what} is malformed: {detail}")]
    Malformed { what: &'static str, detail: String },
    /// The database's schema is newer than this build knows.
    #[error(
        "session store: the database's schema is version {found}, newer than this build's {known}; upgrade the service"
    )]
    SchemaTooNew { found: i64, known: i64 },
}

/// `SELECT <every session column> FROM sessions <rest>`, as one static string.
macro_rules! select_sessions {
    ($rest:literal) => {
        concat!(
            "SELECT uid, session_id, patient_id, procedure_id, identity, model_version, camera, started_ns, ",
            "ended_ns, status, status_message, recording, replica, keyframes FROM sessions ",
            $rest
        )
    };
}

fn db(what: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError {
    move |source| StoreError::Database { what, source }
}

/// The database behind a store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// A session's state in the store.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    /// Streaming now (or its replica stopped without ending it).
    Running,
    /// Ended by its client with `end`, every estimate sent.
    Completed,
    /// The client went away before `end`.
    Cancelled,
    /// Ended by an error (its message is kept).
    Failed,
    /// Its replica stopped (crashed, killed, lost its database) without ending it: the
    /// replica's lease expired ([`Store::interrupt_expired`]); the message says so.
    Interrupted,
}

impl Status {
    /// Every status, in order.
    pub const ALL: [Status; 5] =
        [Status::Running, Status::Completed, Status::Cancelled, Status::Failed, Status::Interrupted];

    /// The stored (and wire) name.
    pub fn name(self) -> &'static str {
        match self {
            Status::Running => "running",
            Status::Completed => "completed",
            Status::Cancelled => "cancelled",
            Status::Failed => "failed",
            Status::Interrupted => "interrupted",
        }
    }

    /// The status called `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Where an estimate's pose came from (the wire's `PoseSource`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    Initial,
    Fused,
    VisionOnly,
    MagneticOnly,
}

impl Source {
    /// Every source, in order.
    pub const ALL: [Source; 4] = [Source::Initial, Source::Fused, Source::VisionOnly, Source::MagneticOnly];

    /// The stored name.
    pub fn name(self) -> &'static str {
        match self {
            Source::Initial => "initial",
            Source::Fused => "fused",
            Source::VisionOnly => "vision_only",
            Source::MagneticOnly => "magnetic_only",
        }
    }

    /// The source called `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// One session's row.
#[derive(Clone, PartialEq)]
pub struct SessionInfo {
    /// The store's key: unique across replicas and restarts ([`SessionInfo::new_uid`]).
    pub uid: String,
    /// The id the client chose (also the recording's name); not unique over time.
    pub session_id: String,
    /// The patient identifier the client supplied (never logged).
    pub patient_id: Option<String>,
    /// The procedure (examination) identifier the client supplied (never logged).
    pub procedure_id: Option<String>,
    /// The authenticated identity that streamed it, when the service authenticates.
    pub identity: Option<String>,
    /// The model version that produced its estimates.
    pub model_version: String,
    /// The camera, as a short description (`640x480 fx=... fy=...`).
    pub camera: String,
    /// Start, wall clock, ns since the Unix epoch.
    pub started_ns: i64,
    /// End, wall clock, ns since the Unix epoch (`None` while running).
    pub ended_ns: Option<i64>,
    pub status: Status,
    /// The final status's message, for a failed session.
    pub status_message: Option<String>,
    /// The recording's path, when recorded.
    pub recording: Option<String>,
    /// The fusion replica that ran it.
    pub replica: String,
    /// Keyframe estimates stored (updated at the end).
    pub keyframes: i64,
}

impl fmt::Debug for SessionInfo {
    // Leaves the patient and procedure identifiers out: a Debug print may reach a log.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SessionInfo")
            .field("uid", &self.uid)
            .field("session_id", &self.session_id)
            .field("patient_id", &self.patient_id.as_ref().map(|_| "<set>"))
            .field("procedure_id", &self.procedure_id.as_ref().map(|_| "<set>"))
            .field("model_version", &self.model_version)
            .field("started_ns", &self.started_ns)
            .field("ended_ns", &self.ended_ns)
            .field("status", &self.status)
            .field("keyframes", &self.keyframes)
            .finish_non_exhaustive()
    }
}

impl SessionInfo {
    /// A key for a new session: 32 hex digits from the session id, the replica, the start time
    /// and a process-wide counter (unique without a round trip to the database).
    pub fn new_uid(session_id: &str, replica: &str, started_ns: i64) -> String {
        use sha2::{Digest, Sha256};
        use std::sync::atomic::{AtomicU64, Ordering};
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let mut h = Sha256::new();
        for part in [session_id.as_bytes(), replica.as_bytes(), &started_ns.to_le_bytes(), &n.to_le_bytes()] {
            h.update((part.len() as u64).to_le_bytes());
            h.update(part);
        }
        h.update(std::process::id().to_le_bytes());
        h.finalize()[..16].iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// One estimate's row.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// The frame's sequence number.
    pub sequence: i64,
    /// The frame's time, ns (the session's clock).
    pub timestamp_ns: i64,
    pub source: Source,
    /// Camera position in the world frame, metres.
    pub position: [f64; 3],
    /// Camera orientation, camera -> world, as (w, x, y, z).
    pub orientation: [f64; 4],
    /// Whether the frame is a keyframe.
    pub keyframe: bool,
    /// The magnet's fitted position the estimate used, metres.
    pub magnetic_position: Option<[f64; 3]>,
    /// Receipt of the frame to the estimate being sent, ns.
    pub latency_ns: Option<i64>,
    /// The pose's uncertainty, when the model that produced it has one (the filters).
    pub covariance: Option<Covariance>,
}

/// An estimate's covariance (the wire's `PoseCovariance`). The pose's error is
/// `[dp_x, dp_y, dp_z, dth_x, dth_y, dth_z]`: the camera position's error in the world frame
/// (m), the orientation's as a right perturbation `R = R_hat Exp(dth)` in the camera frame
/// (rad). Row-major; m^2, m rad, rad^2.
#[derive(Debug, Clone, PartialEq)]
pub struct Covariance {
    /// The position block, 3x3 (m^2).
    pub position: [f64; 9],
    /// The whole 6x6 pose covariance, when the model estimates the orientation's uncertainty
    /// too (36 values; `None` for a position-only filter).
    pub pose: Option<Vec<f64>>,
}

impl Covariance {
    /// Per-axis position standard deviations (world x, y, z), m.
    pub fn position_sigmas(&self) -> [f64; 3] {
        [0, 4, 8].map(|i| self.position[i].max(0.0).sqrt())
    }

    /// Per-axis rotation standard deviations (camera x, y, z), rad, when known.
    pub fn rotation_sigmas(&self) -> Option<[f64; 3]> {
        let pose = self.pose.as_ref().filter(|p| p.len() == 36)?;
        Some([21, 28, 35].map(|i| pose[i].max(0.0).sqrt()))
    }

    /// The root-mean-square position sigma, sqrt(trace / 3), m.
    pub fn mean_position_sigma(&self) -> f64 {
        ((self.position[0] + self.position[4] + self.position[8]).max(0.0) / 3.0).sqrt()
    }
}

/// Values as the store keeps them: space-separated, shortest round-trip form.
fn encode_values(values: &[f64]) -> String {
    values.iter().map(f64::to_string).collect::<Vec<_>>().join(" ")
}

fn decode_values(text: &str, n: usize, column: &str) -> Result<Vec<f64>, StoreError> {
    let values: Vec<f64> = text
        .split_ascii_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|e| StoreError::Malformed { what: "estimate", detail: format!("{column}: {e}") })?;
    if values.len() != n {
        return Err(StoreError::Malformed {
            what: "estimate",
            detail: format!("{column}: {} values, expected {n}", values.len()),
        });
    }
    Ok(values)
}

/// What [`Store::list`] returns: any field set narrows it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Filter {
    pub patient_id: Option<String>,
    pub procedure_id: Option<String>,
    pub status: Option<Status>,
    pub model_version: Option<String>,
    /// Sessions started at or after, ns since the epoch.
    pub started_from_ns: Option<i64>,
    /// Sessions started before, ns since the epoch.
    pub started_before_ns: Option<i64>,
    /// At most this many (newest first); 0 is [`DEFAULT_LIST_LIMIT`].
    pub limit: u32,
    /// Skip this many of the matches (paging).
    pub offset: u32,
}

/// Sessions a list returns when its limit is 0.
pub const DEFAULT_LIST_LIMIT: u32 = 100;
/// The most sessions a list returns.
pub const MAX_LIST_LIMIT: u32 = 1000;

/// One audit row: who did what to which session, when.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuditEntry {
    /// Wall clock, ns since the Unix epoch.
    pub at_ns: i64,
    /// The authenticated identity (`anonymous` on a service without authentication).
    pub identity: String,
    /// `list`, `get`, `watch`, `export:<format>`, `delete`, `retention-delete`, `audit`.
    pub action: String,
    /// The session's uid (empty for a list).
    pub target: String,
    /// What else matters (a list's filter, without identifiers; an outcome).
    pub detail: String,
}

/// Now, ns since the Unix epoch.
pub fn now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// The store: a connection pool and the backend's name. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
}

/// How long a SQLite connection waits for a lock held by another connection before the write
/// fails (and the journal retries it later).
pub const SQLITE_BUSY_TIMEOUT: Duration = Duration::from_millis(500);

impl Store {
    /// The default store of a data directory: `sqlite://<dir>/sessions.db`.
    pub fn default_url(data_dir: &Path) -> String {
        format!("sqlite://{}", data_dir.join("sessions.db").display())
    }

    /// Connects to `url` (`sqlite://PATH`, `sqlite::memory:`, `postgres://...`), creating a
    /// SQLite file (and its directory) if missing, and brings the schema to this build's
    /// version.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        sqlx::any::install_default_drivers();
        let (backend, url) = if let Some(rest) = url.strip_prefix("sqlite:") {
            let path = rest.trim_start_matches("//");
            let path = path.split('?').next().unwrap_or(path);
            if path != ":memory:"
                && !path.is_empty()
                && let Some(dir) = Path::new(path).parent().filter(|d| !d.as_os_str().is_empty())
            {
                std::fs::create_dir_all(dir).map_err(|e| StoreError::Url {
                    url: url.into(),
                    detail: format!("cannot create {}: {e}", dir.display()),
                })?;
            }
            let url = if url.contains('?') { url.to_string() } else { format!("{url}?mode=rwc") };
            (Backend::Sqlite, url)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            (Backend::Postgres, url.to_string())
        } else {
            return Err(StoreError::Url {
                url: url.into(),
                detail: "expected sqlite://PATH or postgres://USER@HOST/DB".into(),
            });
        };
        let memory = url.contains(":memory:");
        let options = AnyPoolOptions::new()
            // One in-memory SQLite database lives in one connection.
            .max_connections(if memory { 1 } else { 4 })
            .min_connections(if memory { 1 } else { 0 })
            .idle_timeout(if memory { None } else { Some(Duration::from_secs(60)) })
            .acquire_timeout(Duration::from_secs(5))
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if backend == Backend::Sqlite {
                        use sqlx::Executor;
                        // WAL: readers (lists, exports) never block the journal's writes.
                        conn.execute("PRAGMA journal_mode = WAL").await?;
                        conn.execute("PRAGMA synchronous = NORMAL").await?;
                        conn.execute("PRAGMA busy_timeout = 500").await?;
                    }
                    Ok(())
                })
            });
        let pool = options.connect(&url).await.map_err(db("connecting"))?;
        let store = Self { pool, backend };
        schema::migrate(&store).await?;
        Ok(store)
    }

    /// The database behind it.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub(crate) fn pool(&self) -> &AnyPool {
        &self.pool
    }

    /// Closes the pool (waits for connections in use).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Stores a new session (an existing uid is left as it is: a retried write).
    pub async fn insert_session(&self, s: &SessionInfo) -> Result<(), StoreError> {
        let mut conn = self.pool.acquire().await.map_err(db("connecting"))?;
        insert_session(&mut conn, s).await
    }

    /// Sessions matching `filter`, newest first.
    pub async fn list(&self, filter: &Filter) -> Result<Vec<SessionInfo>, StoreError> {
        let limit = if filter.limit == 0 { DEFAULT_LIST_LIMIT } else { filter.limit.min(MAX_LIST_LIMIT) };
        let rows = sqlx::query(select_sessions!(
            "WHERE ($1 IS NULL OR patient_id = $1) AND ($2 IS NULL OR procedure_id = $2) \
             AND ($3 IS NULL OR status = $3) AND ($4 IS NULL OR model_version = $4) \
             AND ($5 IS NULL OR started_ns >= $5) AND ($6 IS NULL OR started_ns < $6) \
             ORDER BY started_ns DESC, uid LIMIT $7 OFFSET $8"
        ))
        .bind(filter.patient_id.clone())
        .bind(filter.procedure_id.clone())
        .bind(filter.status.map(|s| s.name().to_string()))
        .bind(filter.model_version.clone())
        .bind(filter.started_from_ns)
        .bind(filter.started_before_ns)
        .bind(i64::from(limit))
        .bind(i64::from(filter.offset))
        .fetch_all(&self.pool)
        .await
        .map_err(db("listing sessions"))?;
        rows.iter().map(session_from_row).collect()
    }

    /// The session `uid`.
    pub async fn get(&self, uid: &str) -> Result<Option<SessionInfo>, StoreError> {
        let row = sqlx::query(select_sessions!("WHERE uid = $1"))
            .bind(uid.to_string())
            .fetch_optional(&self.pool)
            .await
            .map_err(db("reading a session"))?;
        row.as_ref().map(session_from_row).transpose()
    }

    /// The session `uid`'s estimates, in sequence order.
    pub async fn trajectory(&self, uid: &str) -> Result<Vec<Estimate>, StoreError> {
        let rows = sqlx::query(
            "SELECT sequence, timestamp_ns, source, px, py, pz, qw, qx, qy, qz, keyframe, mx, my, mz, latency_ns, \
             cov_position, cov_pose FROM estimates WHERE uid = $1 ORDER BY sequence",
        )
        .bind(uid.to_string())
        .fetch_all(&self.pool)
        .await
        .map_err(db("reading a trajectory"))?;
        rows.iter().map(estimate_from_row).collect()
    }

    /// At most `limit` of the session `uid`'s estimates with a sequence after `after` (all
    /// when `None`), in sequence order: a page of a trajectory, for following a session that
    /// another replica is writing (`WatchSession` through the shared store).
    pub async fn trajectory_after(
        &self,
        uid: &str,
        after: Option<i64>,
        limit: u32,
    ) -> Result<Vec<Estimate>, StoreError> {
        let rows = sqlx::query(
            "SELECT sequence, timestamp_ns, source, px, py, pz, qw, qx, qy, qz, keyframe, mx, my, mz, latency_ns, \
             cov_position, cov_pose FROM estimates WHERE uid = $1 AND sequence > $2 ORDER BY sequence LIMIT $3",
        )
        .bind(uid.to_string())
        .bind(after.unwrap_or(i64::MIN))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await
        .map_err(db("reading a trajectory"))?;
        rows.iter().map(estimate_from_row).collect()
    }

    /// Deletes the session `uid` and its estimates; whether it existed. The recording is the
    /// caller's (its path is in the session's row).
    pub async fn delete(&self, uid: &str) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await.map_err(db("deleting a session"))?;
        sqlx::query("DELETE FROM estimates WHERE uid = $1")
            .bind(uid.to_string())
            .execute(&mut *tx)
            .await
            .map_err(db("deleting a session's estimates"))?;
        let n = sqlx::query("DELETE FROM sessions WHERE uid = $1")
            .bind(uid.to_string())
            .execute(&mut *tx)
            .await
            .map_err(db("deleting a session"))?
            .rows_affected();
        tx.commit().await.map_err(db("deleting a session"))?;
        Ok(n > 0)
    }

    /// Sessions that ended before `before_ns` (the retention policy's candidates), oldest first.
    pub async fn ended_before(&self, before_ns: i64, limit: u32) -> Result<Vec<SessionInfo>, StoreError> {
        let rows =
            sqlx::query(select_sessions!("WHERE ended_ns IS NOT NULL AND ended_ns < $1 ORDER BY ended_ns LIMIT $2"))
                .bind(before_ns)
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await
                .map_err(db("finding expired sessions"))?;
        rows.iter().map(session_from_row).collect()
    }

    /// Renews `replica`'s lease: it is alive at `now_ns` and until `now_ns + lease` (the row is
    /// created on the first call). A replica renews it well within the lease (a third of it).
    pub async fn heartbeat(&self, replica: &str, now_ns: i64, lease: Duration) -> Result<(), StoreError> {
        let expires = now_ns.saturating_add(i64::try_from(lease.as_nanos()).unwrap_or(i64::MAX));
        sqlx::query(
            "INSERT INTO replicas (replica, heartbeat_ns, expires_ns) VALUES ($1, $2, $3) \
             ON CONFLICT (replica) DO UPDATE SET heartbeat_ns = $2, expires_ns = $3",
        )
        .bind(replica.to_string())
        .bind(now_ns)
        .bind(expires)
        .execute(&self.pool)
        .await
        .map_err(db("renewing the replica's lease"))?;
        Ok(())
    }

    /// Marks `interrupted` (ended at `now_ns`, with a message naming the replica) every
    /// `running` session of a replica whose lease expired before `now_ns`, and forgets those
    /// leases; how many sessions it marked. Sessions of a replica that never held a lease (a
    /// build from before leases) are left as they are. If that replica was only cut off from
    /// the database, its journal's end of the session later replaces the status.
    pub async fn interrupt_expired(&self, now_ns: i64) -> Result<u64, StoreError> {
        let mut tx = self.pool.begin().await.map_err(db("interrupting sessions of expired replicas"))?;
        let n = sqlx::query(
            "UPDATE sessions SET status = $2, ended_ns = $1, \
             status_message = 'its fusion replica ' || replica || ' stopped renewing its lease in the session store \
             (it crashed, was killed, or lost its database) before the session ended; the estimates stored are \
             those it wrote', \
             keyframes = (SELECT COUNT(*) FROM estimates WHERE estimates.uid = sessions.uid AND keyframe = 1) \
             WHERE status = $3 AND replica IN (SELECT replica FROM replicas WHERE expires_ns < $1)",
        )
        .bind(now_ns)
        .bind(Status::Interrupted.name().to_string())
        .bind(Status::Running.name().to_string())
        .execute(&mut *tx)
        .await
        .map_err(db("interrupting sessions of expired replicas"))?
        .rows_affected();
        sqlx::query("DELETE FROM replicas WHERE expires_ns < $1")
            .bind(now_ns)
            .execute(&mut *tx)
            .await
            .map_err(db("forgetting expired leases"))?;
        tx.commit().await.map_err(db("interrupting sessions of expired replicas"))?;
        Ok(n)
    }

    /// Marks `interrupted` every `running` session of `replica` itself: what a replica
    /// restarting under a fixed name (`--replica`) left behind in its earlier life. How many.
    pub async fn interrupt_own(&self, replica: &str, now_ns: i64) -> Result<u64, StoreError> {
        let n = sqlx::query(
            "UPDATE sessions SET status = $2, ended_ns = $1, \
             status_message = 'its fusion replica ' || replica || ' restarted before the session ended; the \
             estimates stored are those it wrote', \
             keyframes = (SELECT COUNT(*) FROM estimates WHERE estimates.uid = sessions.uid AND keyframe = 1) \
             WHERE status = $3 AND replica = $4",
        )
        .bind(now_ns)
        .bind(Status::Interrupted.name().to_string())
        .bind(Status::Running.name().to_string())
        .bind(replica.to_string())
        .execute(&self.pool)
        .await
        .map_err(db("interrupting the replica's earlier sessions"))?
        .rows_affected();
        Ok(n)
    }

    /// Gives up `replica`'s lease (a clean stop, after its sessions ended).
    pub async fn release(&self, replica: &str) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM replicas WHERE replica = $1")
            .bind(replica.to_string())
            .execute(&self.pool)
            .await
            .map_err(db("releasing the replica's lease"))?;
        Ok(())
    }

    /// Appends an audit entry.
    pub async fn audit(&self, entry: &AuditEntry) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO audit (at_ns, identity, action, target, detail) VALUES ($1, $2, $3, $4, $5)")
            .bind(entry.at_ns)
            .bind(entry.identity.clone())
            .bind(entry.action.clone())
            .bind(entry.target.clone())
            .bind(entry.detail.clone())
            .execute(&self.pool)
            .await
            .map_err(db("writing the audit trail"))?;
        Ok(())
    }

    /// Audit entries at or after `from_ns` (of `identity`, of `target`, when set), oldest first.
    pub async fn audit_log(
        &self,
        from_ns: i64,
        identity: Option<&str>,
        target: Option<&str>,
        limit: u32,
    ) -> Result<Vec<AuditEntry>, StoreError> {
        let limit = if limit == 0 { DEFAULT_LIST_LIMIT } else { limit.min(MAX_LIST_LIMIT) };
        let rows = sqlx::query(
            "SELECT at_ns, identity, action, target, detail FROM audit WHERE at_ns >= $1 \
             AND ($2 IS NULL OR identity = $2) AND ($3 IS NULL OR target = $3) ORDER BY at_ns LIMIT $4",
        )
        .bind(from_ns)
        .bind(identity.map(str::to_string))
        .bind(target.map(str::to_string))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await
        .map_err(db("reading the audit trail"))?;
        rows.iter()
            .map(|r| {
                Ok(AuditEntry {
                    at_ns: get(r, "at_ns")?,
                    identity: get(r, "identity")?,
                    action: get(r, "action")?,
                    target: get(r, "target")?,
                    detail: get(r, "detail")?,
                })
            })
            .collect()
    }
}

pub(crate) async fn insert_session(conn: &mut sqlx::AnyConnection, s: &SessionInfo) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO sessions (uid, session_id, patient_id, procedure_id, identity, model_version, camera, \
         started_ns, ended_ns, status, status_message, recording, replica, keyframes) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14) ON CONFLICT (uid) DO NOTHING",
    )
    .bind(s.uid.clone())
    .bind(s.session_id.clone())
    .bind(s.patient_id.clone())
    .bind(s.procedure_id.clone())
    .bind(s.identity.clone())
    .bind(s.model_version.clone())
    .bind(s.camera.clone())
    .bind(s.started_ns)
    .bind(s.ended_ns)
    .bind(s.status.name().to_string())
    .bind(s.status_message.clone())
    .bind(s.recording.clone())
    .bind(s.replica.clone())
    .bind(s.keyframes)
    .execute(&mut *conn)
    .await
    .map_err(db("storing a session"))?;
    Ok(())
}

pub(crate) async fn insert_estimate(conn: &mut sqlx::AnyConnection, uid: &str, e: &Estimate) -> Result<(), StoreError> {
    let [px, py, pz] = e.position;
    let [qw, qx, qy, qz] = e.orientation;
    let m = e.magnetic_position;
    sqlx::query(
        "INSERT INTO estimates (uid, sequence, timestamp_ns, source, px, py, pz, qw, qx, qy, qz, keyframe, mx, my, mz, latency_ns, \
         cov_position, cov_pose) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18) \
         ON CONFLICT (uid, sequence) DO NOTHING",
    )
    .bind(uid.to_string())
    .bind(e.sequence)
    .bind(e.timestamp_ns)
    .bind(e.source.name().to_string())
    .bind(px)
    .bind(py)
    .bind(pz)
    .bind(qw)
    .bind(qx)
    .bind(qy)
    .bind(qz)
    .bind(i64::from(e.keyframe))
    .bind(m.map(|m| m[0]))
    .bind(m.map(|m| m[1]))
    .bind(m.map(|m| m[2]))
    .bind(e.latency_ns)
    .bind(e.covariance.as_ref().map(|c| encode_values(&c.position)))
    .bind(e.covariance.as_ref().and_then(|c| c.pose.as_deref()).map(encode_values))
    .execute(&mut *conn)
    .await
    .map_err(db("storing an estimate"))?;
    Ok(())
}

pub(crate) async fn finish_session(
    conn: &mut sqlx::AnyConnection,
    uid: &str,
    ended_ns: i64,
    status: Status,
    message: Option<&str>,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE sessions SET ended_ns = $2, status = $3, status_message = $4, \
         keyframes = (SELECT COUNT(*) FROM estimates WHERE estimates.uid = $1 AND keyframe = 1) WHERE uid = $1",
    )
    .bind(uid.to_string())
    .bind(ended_ns)
    .bind(status.name().to_string())
    .bind(message.map(str::to_string))
    .execute(&mut *conn)
    .await
    .map_err(db("ending a session"))?;
    Ok(())
}

fn get<'r, T>(row: &'r AnyRow, column: &'static str) -> Result<T, StoreError>
where
    T: sqlx::Decode<'r, sqlx::Any> + sqlx::Type<sqlx::Any>,
{
    row.try_get(column).map_err(|e| StoreError::Malformed { what: "row", detail: format!("{column}: {e}") })
}

fn session_from_row(r: &AnyRow) -> Result<SessionInfo, StoreError> {
    let status: String = get(r, "status")?;
    Ok(SessionInfo {
        uid: get(r, "uid")?,
        session_id: get(r, "session_id")?,
        patient_id: get(r, "patient_id")?,
        procedure_id: get(r, "procedure_id")?,
        identity: get(r, "identity")?,
        model_version: get(r, "model_version")?,
        camera: get(r, "camera")?,
        started_ns: get(r, "started_ns")?,
        ended_ns: get(r, "ended_ns")?,
        status: Status::parse(&status)
            .ok_or_else(|| StoreError::Malformed { what: "session", detail: format!("status {status:?}") })?,
        status_message: get(r, "status_message")?,
        recording: get(r, "recording")?,
        replica: get(r, "replica")?,
        keyframes: get(r, "keyframes")?,
    })
}

fn estimate_from_row(r: &AnyRow) -> Result<Estimate, StoreError> {
    let source: String = get(r, "source")?;
    let mx: Option<f64> = get(r, "mx")?;
    let my: Option<f64> = get(r, "my")?;
    let mz: Option<f64> = get(r, "mz")?;
    let keyframe: i64 = get(r, "keyframe")?;
    let cov_position: Option<String> = get(r, "cov_position")?;
    let cov_pose: Option<String> = get(r, "cov_pose")?;
    let covariance = match cov_position {
        None => None,
        Some(text) => {
            let position = decode_values(&text, 9, "cov_position")?;
            let mut block = [0.0; 9];
            block.copy_from_slice(&position);
            let pose = cov_pose.map(|p| decode_values(&p, 36, "cov_pose")).transpose()?;
            Some(Covariance { position: block, pose })
        }
    };
    Ok(Estimate {
        sequence: get(r, "sequence")?,
        timestamp_ns: get(r, "timestamp_ns")?,
        source: Source::parse(&source)
            .ok_or_else(|| StoreError::Malformed { what: "estimate", detail: format!("source {source:?}") })?,
        position: [get(r, "px")?, get(r, "py")?, get(r, "pz")?],
        orientation: [get(r, "qw")?, get(r, "qx")?, get(r, "qy")?, get(r, "qz")?],
        keyframe: keyframe != 0,
        magnetic_position: match (mx, my, mz) {
            (Some(x), Some(y), Some(z)) => Some([x, y, z]),
            _ => None,
        },
        latency_ns: get(r, "latency_ns")?,
        covariance,
    })
}
