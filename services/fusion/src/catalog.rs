//! The session catalog: every session this replica runs goes into the session store
//! (capsule-store: SQLite by default, PostgreSQL for several replicas), and `capsule.v1.Sessions`
//! serves it to hospital back-ends: list, get, watch live, export, delete, and the audit trail.
//!
//! - A session's start, each estimate it sends and its end go to the store's journal without
//!   waiting ([`SessionLog`]): a database that is slow or down never stalls or fails a session;
//!   the journal spools and catches up (capsule-store's `journal`).
//! - A running session also keeps its latest [`LIVE_HISTORY`] estimates in memory and
//!   broadcasts each new one: `WatchSession` replays that history, then follows. A subscriber's
//!   buffer is the broadcast ring ([`Config::watch_buffer`](crate::Config) estimates); one that
//!   falls further behind is ended with DATA_LOSS naming the last sequence it got, and the
//!   session never waits for any subscriber.
//! - Every call is written to the audit trail (identity, time, action, session) **before** it is
//!   answered; when the audit cannot be written the call is refused with UNAVAILABLE (no
//!   unaudited access). Patient and procedure identifiers are never logged; a list's audit
//!   detail says which filters were set, not their values.
//! - A session that runs on **another replica** (several replicas sharing one PostgreSQL store)
//!   is followed through the store: `WatchSession` on any replica sends what the store holds,
//!   then reads the store again every [`FOLLOW_POLL`] (doubling up to 2 s while nothing new
//!   comes) for the estimates after the last one sent, until the session's row is no longer
//!   `running` (its replica ended it, or its lease expired: `interrupted`) and the last estimates
//!   are sent; a row that says running but gets no estimate for [`FOLLOW_IDLE`] ends the follow
//!   with ABORTED, a deleted one with NOT_FOUND. The delay is the owning replica's journal
//!   batching plus the poll; a subscriber that reads slowly only slows its own reads of the
//!   store (bounded channel, nothing dropped; one that takes nothing for 30 s is ended). At most
//!   [`MAX_FOLLOWERS`] such followers per replica (more get RESOURCE_EXHAUSTED), and at most two
//!   of their store reads at once, so they never crowd the journal and the lease out of the
//!   store's connection pool.
//! - Retention (`--retention-days`): ended sessions older than that are deleted with their
//!   recordings, hourly, audited as `retention-policy`.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::sessions_server::Sessions;
use capsule_service::metrics::Gauge;
use capsule_store::export::FhirSystems;
use capsule_store::{
    AuditEntry, Covariance, Estimate, Filter, Journal, JournalConfig, SessionInfo, Source, Status as StoreStatus, Store,
};
use tokio::sync::broadcast;
use tokio_stream::Stream;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use tonic::{Request, Response, Status};

use crate::convert::SessionSetup;

/// Estimates a running session keeps in memory for `WatchSession`'s replay (about 2 MB); a
/// subscriber joining later gets the latest this many, then the live ones (`GetSession` has all).
pub const LIVE_HISTORY: usize = 16_384;
/// Bytes per `ExportSession` chunk.
const EXPORT_CHUNK: usize = 64 * 1024;
/// Interval of the retention sweep and of the store's gauges' update.
const MAINTENANCE_INTERVAL: Duration = Duration::from_secs(5);
const RETENTION_EVERY: u32 = 720; // x 5 s: hourly
/// Identity written to the audit trail when the service does not authenticate.
pub const ANONYMOUS: &str = "anonymous";
/// Interval between a follower's reads of the store (a session running on another replica);
/// it doubles, up to [`FOLLOW_POLL_MAX`], while the session writes nothing new.
pub const FOLLOW_POLL: Duration = Duration::from_millis(250);
const FOLLOW_POLL_MAX: Duration = Duration::from_secs(2);
/// A followed session that writes no estimate for this long ends its followers with ABORTED
/// (its replica may have died without a lease that would mark it interrupted).
pub const FOLLOW_IDLE: Duration = Duration::from_secs(120);
/// A follower whose subscriber does not take an estimate for this long is ended.
const FOLLOW_SEND_TIMEOUT: Duration = Duration::from_secs(30);
/// Estimates a follower reads from the store at once.
const FOLLOW_PAGE: u32 = 1024;
/// Followers of sessions on other replicas that one replica serves at once.
pub const MAX_FOLLOWERS: usize = 64;
/// Store reads of all followers at once (the store's pool is shared with the journal and the
/// lease; followers never take more than this many of its connections).
const FOLLOW_READS: usize = 2;

/// How the catalog is set up (from [`crate::Config`]).
#[derive(Debug, Clone)]
pub struct CatalogConfig {
    pub url: String,
    pub journal: JournalConfig,
    pub watch_buffer: usize,
    pub retention: Option<Duration>,
    pub fhir: FhirSystems,
    pub replica: String,
    pub data_dir: PathBuf,
    /// The replica's lease in the store (`None`: no lease, no sweep).
    pub lease: Option<Duration>,
    /// Where each ended session's FHIR bundle is pushed (`None`: nowhere).
    pub fhir_push: Option<crate::fhir_push::PushConfig>,
}

struct Live {
    history: VecDeque<Estimate>,
    tx: broadcast::Sender<Estimate>,
    model_version: String,
}

pub(crate) struct Inner {
    store: Store,
    journal: Journal,
    live: Mutex<HashMap<Arc<str>, Live>>,
    config: CatalogConfig,
    pusher: std::sync::OnceLock<crate::fhir_push::Pusher>,
    /// Permits of the followers of other replicas' sessions ([`MAX_FOLLOWERS`]).
    followers: Arc<tokio::sync::Semaphore>,
    /// Permits of the followers' store reads ([`FOLLOW_READS`]).
    follow_reads: Arc<tokio::sync::Semaphore>,
}

/// The catalog shared by the fusion sessions and the `Sessions` service. Cheap to clone.
#[derive(Clone)]
pub struct Catalog {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Catalog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Catalog").field("backend", &self.inner.store.backend()).finish_non_exhaustive()
    }
}

/// The store's gauges (`fusion_store_*`).
#[derive(Debug, Clone)]
pub struct StoreGauges {
    pub pending: Gauge,
    pub dropped: Gauge,
    pub failed_batches: Gauge,
    /// The FHIR pushes' outcomes (`--fhir-url`).
    pub fhir_push: crate::fhir_push::PushCounters,
}

impl Catalog {
    /// Opens the store (creating or migrating its schema) and starts the journal and the
    /// maintenance task; the error names the URL and the database's reason.
    pub async fn open(config: CatalogConfig, gauges: StoreGauges) -> Result<Self, String> {
        let store = Store::open(&config.url).await.map_err(|e| e.to_string())?;
        if config.lease.is_some() {
            // Sessions left `running` by an earlier life of this replica's name ended with it.
            match store.interrupt_own(&config.replica, capsule_store::now_ns()).await {
                Ok(0) => {}
                Ok(n) => tracing::warn!(sessions = n, "sessions of this replica's earlier run marked interrupted"),
                Err(e) => tracing::warn!(error = %e, "could not mark this replica's earlier sessions interrupted"),
            }
        }
        let (journal, _task) = Journal::start(store.clone(), config.journal);
        let catalog = Self {
            inner: Arc::new(Inner {
                store,
                journal,
                live: Mutex::new(HashMap::new()),
                config,
                pusher: std::sync::OnceLock::new(),
                followers: Arc::new(tokio::sync::Semaphore::new(MAX_FOLLOWERS)),
                follow_reads: Arc::new(tokio::sync::Semaphore::new(FOLLOW_READS)),
            }),
        };
        if let Some(push) = catalog.inner.config.fhir_push.clone() {
            let pusher =
                crate::fhir_push::Pusher::start(push, Arc::downgrade(&catalog.inner), gauges.fhir_push.clone())?;
            let _ = catalog.inner.pusher.set(pusher);
        }
        tokio::spawn(maintain(Arc::downgrade(&catalog.inner), gauges));
        if let Some(lease) = catalog.inner.config.lease {
            tokio::spawn(keep_lease(Arc::downgrade(&catalog.inner), lease));
        }
        Ok(catalog)
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.inner.store
    }

    pub(crate) fn from_inner(inner: Arc<Inner>) -> Self {
        Self { inner }
    }

    /// The identifier systems of the FHIR exports.
    pub fn fhir_systems(&self) -> &FhirSystems {
        &self.inner.config.fhir
    }

    /// The FHIR pusher's counters, when `--fhir-url` is set.
    pub fn fhir_push_stats(&self) -> Option<Arc<crate::fhir_push::PushStats>> {
        self.inner.pusher.get().map(|p| p.stats().clone())
    }

    /// Waits until every write handed to the journal so far is committed.
    pub async fn flush(&self) -> bool {
        self.inner.journal.flush().await
    }

    /// Registers a starting session; its log takes its estimates and its end.
    pub fn start(
        &self,
        setup: &SessionSetup,
        model_version: &str,
        identity: Option<&str>,
        recording: Option<&Path>,
    ) -> SessionLog {
        let now = capsule_store::now_ns();
        let c = &setup.camera;
        let info = SessionInfo {
            uid: SessionInfo::new_uid(&setup.session_id, &self.inner.config.replica, now),
            session_id: setup.session_id.clone(),
            patient_id: setup.patient_id.clone(),
            procedure_id: setup.procedure_id.clone(),
            identity: identity.map(str::to_string),
            model_version: model_version.to_string(),
            camera: format!(
                "{}{}x{} fx={:.1} fy={:.1} cx={:.1} cy={:.1}",
                if c.name.is_empty() { String::new() } else { format!("{} ", c.name) },
                c.width,
                c.height,
                c.fx_px,
                c.fy_px,
                c.cx_px,
                c.cy_px
            ),
            started_ns: now,
            ended_ns: None,
            status: StoreStatus::Running,
            status_message: None,
            recording: recording.map(|p| p.display().to_string()),
            replica: self.inner.config.replica.clone(),
            keyframes: 0,
        };
        let uid: Arc<str> = info.uid.as_str().into();
        let (tx, _) = broadcast::channel(self.inner.config.watch_buffer.max(1));
        self.inner
            .live
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .insert(uid.clone(), Live { history: VecDeque::new(), tx, model_version: model_version.to_string() });
        self.inner.journal.started(info);
        SessionLog { uid, catalog: self.clone(), ended: std::sync::atomic::AtomicBool::new(false) }
    }
}

/// One running session's side of the catalog. Ending it (or dropping it) ends the session's
/// row and its watchers' streams.
pub struct SessionLog {
    uid: Arc<str>,
    catalog: Catalog,
    ended: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for SessionLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionLog").field("uid", &self.uid).finish_non_exhaustive()
    }
}

impl SessionLog {
    /// The session's store key (its clients may Get/Watch it by this).
    pub fn uid(&self) -> &str {
        &self.uid
    }

    /// Stores and broadcasts an estimate sent to the client (in-band errors are not stored).
    pub fn estimate(&self, e: &v1::PoseEstimate) {
        let Some(estimate) = estimate_from_wire(e) else { return };
        let inner = &self.catalog.inner;
        inner.journal.estimate(&self.uid, estimate.clone());
        let mut live = inner.live.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(l) = live.get_mut(&self.uid) {
            if l.history.len() >= LIVE_HISTORY {
                l.history.pop_front();
            }
            l.history.push_back(estimate.clone());
            // No subscriber is not an error.
            let _ = l.tx.send(estimate);
        }
    }

    /// The session ended: with `Ok` (completed), cancelled by its client, or failed.
    pub fn end(&self, status: StoreStatus, message: Option<String>) {
        if self.ended.swap(true, std::sync::atomic::Ordering::Relaxed) {
            return;
        }
        let inner = &self.catalog.inner;
        inner.journal.ended(&self.uid, capsule_store::now_ns(), status, message);
        if let Some(pusher) = inner.pusher.get() {
            pusher.ended(&self.uid);
        }
        // Dropping the sender ends the watchers' streams once they have read what it holds.
        inner.live.lock().unwrap_or_else(PoisonError::into_inner).remove(&self.uid);
    }
}

impl Drop for SessionLog {
    fn drop(&mut self) {
        self.end(StoreStatus::Failed, Some("the session ended without a status (service stopping)".into()));
    }
}

fn estimate_from_wire(e: &v1::PoseEstimate) -> Option<Estimate> {
    if e.error.is_some() {
        return None;
    }
    let pose = e.pose.as_ref()?;
    let p = pose.position_m.as_ref()?;
    let q = pose.orientation.as_ref()?;
    let source = source_of(e.source).unwrap_or(Source::Initial);
    Some(Estimate {
        sequence: i64::try_from(e.sequence).ok()?,
        timestamp_ns: i64::try_from(e.timestamp_ns).ok()?,
        source,
        position: [p.x, p.y, p.z],
        orientation: [q.w, q.x, q.y, q.z],
        keyframe: e.keyframe,
        magnetic_position: e.magnetic.as_ref().and_then(|m| m.position_m.as_ref()).map(|m| [m.x, m.y, m.z]),
        latency_ns: e.latency.as_ref().and_then(|l| i64::try_from(l.total_ns).ok()).filter(|&l| l > 0),
        covariance: e.covariance.as_ref().and_then(covariance_from_wire),
    })
}

/// The store's form of a wire covariance (`None` unless it has the 9 position values and,
/// if any, the 36 pose values).
fn covariance_from_wire(c: &v1::PoseCovariance) -> Option<Covariance> {
    let position: [f64; 9] = c.position.as_slice().try_into().ok()?;
    let pose = match c.pose.len() {
        0 => None,
        36 => Some(c.pose.clone()),
        _ => return None,
    };
    Some(Covariance { position, pose })
}

/// The wire form of a stored covariance (the sigmas derived again from its diagonal).
pub fn covariance_to_wire(c: &Covariance) -> v1::PoseCovariance {
    let vector = |[x, y, z]: [f64; 3]| v1::Vector3 { x, y, z };
    v1::PoseCovariance {
        pose: c.pose.clone().unwrap_or_default(),
        position: c.position.to_vec(),
        position_sigma_m: Some(vector(c.position_sigmas())),
        rotation_sigma_rad: c.rotation_sigmas().map(vector),
    }
}

fn estimate_to_wire(e: &Estimate, model_version: &str) -> v1::PoseEstimate {
    let [x, y, z] = e.position;
    let [w, qx, qy, qz] = e.orientation;
    let timestamp_ns = u64::try_from(e.timestamp_ns).unwrap_or(0);
    v1::PoseEstimate {
        sequence: u64::try_from(e.sequence).unwrap_or(0),
        timestamp_ns,
        pose: Some(v1::Pose {
            timestamp_ns,
            position_m: Some(v1::Vector3 { x, y, z }),
            orientation: Some(v1::Quaternion { w, x: qx, y: qy, z: qz }),
        }),
        source: match e.source {
            Source::Initial => v1::PoseSource::Initial,
            Source::Fused => v1::PoseSource::Fused,
            Source::VisionOnly => v1::PoseSource::VisionOnly,
            Source::MagneticOnly => v1::PoseSource::MagneticOnly,
        } as i32,
        latency: e
            .latency_ns
            .map(|l| v1::StageLatency { total_ns: u64::try_from(l).unwrap_or(0), ..Default::default() }),
        model_version: model_version.to_string(),
        magnetic: e
            .magnetic_position
            .map(|[x, y, z]| v1::MagneticPose { position_m: Some(v1::Vector3 { x, y, z }), ..Default::default() }),
        error: None,
        keyframe: e.keyframe,
        covariance: e.covariance.as_ref().map(covariance_to_wire),
    }
}

/// The store's source of a wire `PoseSource` (`None`: unspecified or unknown).
pub fn source_of(source: i32) -> Option<Source> {
    match v1::PoseSource::try_from(source).ok()? {
        v1::PoseSource::Fused => Some(Source::Fused),
        v1::PoseSource::VisionOnly => Some(Source::VisionOnly),
        v1::PoseSource::MagneticOnly => Some(Source::MagneticOnly),
        v1::PoseSource::Initial => Some(Source::Initial),
        v1::PoseSource::Unspecified => None,
    }
}

/// A wire `PoseSource`'s name as the store, the HTTP API and the CLI spell it.
pub fn source_name(source: i32) -> &'static str {
    source_of(source).map_or("unspecified", Source::name)
}

/// The store's status of a wire `SessionStatus` (`None`: unspecified).
pub fn status_of(status: v1::SessionStatus) -> Option<StoreStatus> {
    match status {
        v1::SessionStatus::Running => Some(StoreStatus::Running),
        v1::SessionStatus::Completed => Some(StoreStatus::Completed),
        v1::SessionStatus::Cancelled => Some(StoreStatus::Cancelled),
        v1::SessionStatus::Failed => Some(StoreStatus::Failed),
        v1::SessionStatus::Interrupted => Some(StoreStatus::Interrupted),
        v1::SessionStatus::Unspecified => None,
    }
}

/// A wire `SessionStatus`'s name as the store, the HTTP API and the CLI spell it.
pub fn status_name(status: i32) -> &'static str {
    v1::SessionStatus::try_from(status).ok().and_then(status_of).map_or("unspecified", StoreStatus::name)
}

/// The wire form of a store status.
pub fn status_to_wire(s: StoreStatus) -> v1::SessionStatus {
    match s {
        StoreStatus::Running => v1::SessionStatus::Running,
        StoreStatus::Completed => v1::SessionStatus::Completed,
        StoreStatus::Cancelled => v1::SessionStatus::Cancelled,
        StoreStatus::Failed => v1::SessionStatus::Failed,
        StoreStatus::Interrupted => v1::SessionStatus::Interrupted,
    }
}

fn summary_to_wire(s: &SessionInfo) -> v1::SessionSummary {
    v1::SessionSummary {
        uid: s.uid.clone(),
        session_id: s.session_id.clone(),
        patient_id: s.patient_id.clone().unwrap_or_default(),
        procedure_id: s.procedure_id.clone().unwrap_or_default(),
        identity: s.identity.clone().unwrap_or_default(),
        model_version: s.model_version.clone(),
        camera: s.camera.clone(),
        started_unix_ns: u64::try_from(s.started_ns).unwrap_or(0),
        ended_unix_ns: s.ended_ns.and_then(|e| u64::try_from(e).ok()).unwrap_or(0),
        status: status_to_wire(s.status) as i32,
        status_message: s.status_message.clone().unwrap_or_default(),
        recorded: s.recording.is_some(),
        keyframes: u64::try_from(s.keyframes).unwrap_or(0),
        replica: s.replica.clone(),
    }
}

/// Longest identifier a filter or a uid may carry.
const MAX_ID_LEN: usize = 128;

fn checked_id<'a>(what: &str, value: &'a str) -> Result<&'a str, Status> {
    if value.len() > MAX_ID_LEN || value.chars().any(|c| c.is_control()) {
        return Err(Status::invalid_argument(format!(
            "{what} must be at most {MAX_ID_LEN} characters without control characters"
        )));
    }
    Ok(value)
}

fn opt(value: &str) -> Option<String> {
    (!value.is_empty()).then(|| value.to_string())
}

fn unix_ns(what: &str, v: u64) -> Result<Option<i64>, Status> {
    if v == 0 {
        return Ok(None);
    }
    i64::try_from(v).map(Some).map_err(|_| Status::invalid_argument(format!("{what} is beyond the year 2262")))
}

fn store_error(e: capsule_store::StoreError) -> Status {
    tracing::warn!(error = %e, "session store call failed");
    Status::unavailable(format!("{e}; retry when the database answers"))
}

/// The `capsule.v1.Sessions` service over a catalog.
#[derive(Debug, Clone)]
pub struct SessionsService {
    catalog: Catalog,
}

impl SessionsService {
    pub fn new(catalog: Catalog) -> Self {
        Self { catalog }
    }

    /// Writes the audit entry of a call, or refuses the call.
    async fn audit<T>(&self, request: &Request<T>, action: &str, target: &str, detail: String) -> Result<(), Status> {
        let identity = request
            .extensions()
            .get::<capsule_service::auth::Identity>()
            .map_or_else(|| ANONYMOUS.to_string(), |i| i.name.clone());
        let entry = AuditEntry {
            at_ns: capsule_store::now_ns(),
            identity,
            action: action.to_string(),
            target: target.to_string(),
            detail,
        };
        self.catalog.store().audit(&entry).await.map_err(|e| {
            tracing::warn!(error = %e, action, "audit trail not written; call refused");
            Status::unavailable(format!("the audit trail cannot be written ({e}); the call is refused, retry later"))
        })
    }

    async fn session(&self, uid: &str) -> Result<SessionInfo, Status> {
        let uid = checked_id("uid", uid)?;
        if uid.is_empty() {
            return Err(Status::invalid_argument("uid is empty: give a session's uid (ListSessions lists them)"));
        }
        self.catalog
            .store()
            .get(uid)
            .await
            .map_err(store_error)?
            .ok_or_else(|| Status::not_found(format!("no session with uid {uid:?} in the store")))
    }
}

/// Follows a session another replica runs through the store (see the module docs): its
/// estimates in order, then the end once its row is no longer running. Ends early when the
/// subscriber goes away or stops reading ([`FOLLOW_SEND_TIMEOUT`]), with NOT_FOUND when the
/// session is deleted meanwhile, with ABORTED when it writes nothing for [`FOLLOW_IDLE`], and
/// with UNAVAILABLE when the store stops answering.
async fn follow(
    store: Store,
    session: SessionInfo,
    tx: tokio::sync::mpsc::Sender<Result<v1::PoseEstimate, Status>>,
    _permit: tokio::sync::OwnedSemaphorePermit,
    reads: Arc<tokio::sync::Semaphore>,
) {
    let uid = session.uid.as_str();
    let mut last: Option<i64> = None;
    let mut ended = false;
    let mut poll = FOLLOW_POLL;
    let mut last_new = tokio::time::Instant::now();
    loop {
        let page = {
            let Ok(_read) = reads.acquire().await else { return };
            store.trajectory_after(uid, last, FOLLOW_PAGE).await
        };
        let page = match page {
            Ok(page) => page,
            Err(e) => {
                let _ = tx.send(Err(store_error(e))).await;
                return;
            }
        };
        let full = page.len() == FOLLOW_PAGE as usize;
        if !page.is_empty() {
            last_new = tokio::time::Instant::now();
            poll = FOLLOW_POLL;
        }
        for e in &page {
            last = Some(e.sequence);
            let sent =
                tokio::time::timeout(FOLLOW_SEND_TIMEOUT, tx.send(Ok(estimate_to_wire(e, &session.model_version))));
            if !matches!(sent.await, Ok(Ok(()))) {
                return;
            }
        }
        if full {
            continue;
        }
        if ended {
            // Read once more after the row said it ended: the last estimates are in.
            return;
        }
        if last_new.elapsed() >= FOLLOW_IDLE {
            let _ = tx
                .send(Err(Status::aborted(format!(
                    "session {uid} wrote no estimate for {} s while its row says running (its replica {:?} \
                     may be gone without a lease); GetSession has what is stored",
                    FOLLOW_IDLE.as_secs(),
                    session.replica
                ))))
                .await;
            return;
        }
        tokio::select! {
            () = tokio::time::sleep(poll) => {}
            () = tx.closed() => return,
        }
        poll = (poll * 2).min(FOLLOW_POLL_MAX);
        let now = {
            let Ok(_read) = reads.acquire().await else { return };
            store.get(uid).await
        };
        match now {
            Ok(Some(now)) => ended = now.status != StoreStatus::Running,
            Ok(None) => {
                let _ =
                    tx.send(Err(Status::not_found(format!("session {uid} was deleted while it was followed")))).await;
                return;
            }
            Err(e) => {
                let _ = tx.send(Err(store_error(e))).await;
                return;
            }
        }
    }
}

/// `WatchSession`'s response: the replay, then the live estimates; ends with DATA_LOSS when
/// the subscriber fell behind the broadcast ring.
struct WatchStream {
    replay: VecDeque<Estimate>,
    live: Option<BroadcastStream<Estimate>>,
    model_version: String,
    last: Option<i64>,
}

impl Stream for WatchStream {
    type Item = Result<v1::PoseEstimate, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let me = &mut *self;
        if let Some(e) = me.replay.pop_front() {
            me.last = Some(e.sequence);
            return Poll::Ready(Some(Ok(estimate_to_wire(&e, &me.model_version))));
        }
        let Some(live) = me.live.as_mut() else { return Poll::Ready(None) };
        loop {
            return match Pin::new(&mut *live).poll_next(cx) {
                Poll::Pending => Poll::Pending,
                Poll::Ready(None) => {
                    me.live = None;
                    Poll::Ready(None)
                }
                Poll::Ready(Some(Ok(e))) => {
                    // The replay may already hold an estimate broadcast while it was taken.
                    if me.last.is_some_and(|l| e.sequence <= l) {
                        continue;
                    }
                    me.last = Some(e.sequence);
                    Poll::Ready(Some(Ok(estimate_to_wire(&e, &me.model_version))))
                }
                Poll::Ready(Some(Err(BroadcastStreamRecvError::Lagged(n)))) => {
                    me.live = None;
                    Poll::Ready(Some(Err(Status::data_loss(format!(
                        "this subscriber fell {n} estimates behind the session (the service keeps a bounded \
                         buffer per subscriber); the last estimate received was sequence {}; GetSession has \
                         the whole trajectory, WatchSession again follows from now",
                        me.last.map_or_else(|| "none".to_string(), |l| l.to_string())
                    )))))
                }
            };
        }
    }
}

/// Exported bytes in chunks.
struct Chunks {
    data: Vec<u8>,
    at: usize,
    content_type: Option<String>,
}

impl Stream for Chunks {
    type Item = Result<v1::ExportChunk, Status>;

    fn poll_next(mut self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let me = &mut *self;
        if me.at >= me.data.len() && me.content_type.is_none() {
            return Poll::Ready(None);
        }
        let end = (me.at + EXPORT_CHUNK).min(me.data.len());
        let chunk = v1::ExportChunk {
            content_type: me.content_type.take().unwrap_or_default(),
            data: me.data[me.at..end].to_vec(),
        };
        me.at = end;
        Poll::Ready(Some(Ok(chunk)))
    }
}

#[tonic::async_trait]
impl Sessions for SessionsService {
    async fn list_sessions(
        &self,
        request: Request<v1::ListSessionsRequest>,
    ) -> Result<Response<v1::ListSessionsResponse>, Status> {
        let r = request.get_ref();
        let status = match v1::SessionStatus::try_from(r.status) {
            Ok(status) => status_of(status),
            Err(_) => return Err(Status::invalid_argument(format!("status {} is not a SessionStatus", r.status))),
        };
        let filter = Filter {
            patient_id: opt(checked_id("patient_id", &r.patient_id)?),
            procedure_id: opt(checked_id("procedure_id", &r.procedure_id)?),
            status,
            model_version: opt(checked_id("model_version", &r.model_version)?),
            started_from_ns: unix_ns("started_from_unix_ns", r.started_from_unix_ns)?,
            started_before_ns: unix_ns("started_before_unix_ns", r.started_before_unix_ns)?,
            limit: r.limit,
            offset: r.offset,
        };
        // Which filters were set, not their values (identifiers stay out of the trail's text).
        let set: Vec<&str> = [
            ("patient", filter.patient_id.is_some()),
            ("procedure", filter.procedure_id.is_some()),
            ("status", filter.status.is_some()),
            ("model", filter.model_version.is_some()),
            ("time", filter.started_from_ns.is_some() || filter.started_before_ns.is_some()),
        ]
        .into_iter()
        .filter_map(|(n, s)| s.then_some(n))
        .collect();
        self.audit(
            &request,
            "list",
            "",
            format!("filters: {}", if set.is_empty() { "none".into() } else { set.join(",") }),
        )
        .await?;
        let sessions = self.catalog.store().list(&filter).await.map_err(store_error)?;
        Ok(Response::new(v1::ListSessionsResponse { sessions: sessions.iter().map(summary_to_wire).collect() }))
    }

    async fn get_session(
        &self,
        request: Request<v1::GetSessionRequest>,
    ) -> Result<Response<v1::SessionDetail>, Status> {
        let session = self.session(&request.get_ref().uid).await?;
        self.audit(&request, "get", &session.uid, String::new()).await?;
        let estimates = if request.get_ref().summary_only {
            Vec::new()
        } else {
            self.catalog.store().trajectory(&session.uid).await.map_err(store_error)?
        };
        Ok(Response::new(v1::SessionDetail {
            session: Some(summary_to_wire(&session)),
            estimates: estimates.iter().map(|e| estimate_to_wire(e, &session.model_version)).collect(),
        }))
    }

    type WatchSessionStream = Pin<Box<dyn Stream<Item = Result<v1::PoseEstimate, Status>> + Send>>;

    async fn watch_session(
        &self,
        request: Request<v1::WatchSessionRequest>,
    ) -> Result<Response<Self::WatchSessionStream>, Status> {
        let uid = checked_id("uid", &request.get_ref().uid)?.to_string();
        let live = {
            let live = self.catalog.inner.live.lock().unwrap_or_else(PoisonError::into_inner);
            live.get(uid.as_str()).map(|l| (l.history.clone(), l.tx.subscribe(), l.model_version.clone()))
        };
        let stream = match live {
            Some((history, rx, model_version)) => {
                self.audit(&request, "watch", &uid, "live".into()).await?;
                WatchStream { replay: history, live: Some(BroadcastStream::new(rx)), model_version, last: None }
            }
            None => {
                let session = self.session(&uid).await?;
                // Running on another replica: followed through the shared store. A row of this
                // replica's own that is running but not live here is a leftover (its end was not
                // written): what it holds, then the end.
                if session.status == StoreStatus::Running && session.replica != self.catalog.inner.config.replica {
                    let permit = self.catalog.inner.followers.clone().try_acquire_owned().map_err(|_| {
                        Status::resource_exhausted(format!(
                            "this replica already follows {MAX_FOLLOWERS} sessions of other replicas; watch \
                             from another replica or retry later"
                        ))
                    })?;
                    self.audit(&request, "watch", &uid, "followed through the store".into()).await?;
                    let (tx, rx) = tokio::sync::mpsc::channel(64);
                    let store = self.catalog.store().clone();
                    let reads = self.catalog.inner.follow_reads.clone();
                    tokio::spawn(follow(store, session, tx, permit, reads));
                    return Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))));
                }
                // Ended: what the store has, then the end.
                self.audit(&request, "watch", &uid, "stored".into()).await?;
                let estimates = self.catalog.store().trajectory(&uid).await.map_err(store_error)?;
                WatchStream { replay: estimates.into(), live: None, model_version: session.model_version, last: None }
            }
        };
        Ok(Response::new(Box::pin(stream)))
    }

    type ExportSessionStream = Pin<Box<dyn Stream<Item = Result<v1::ExportChunk, Status>> + Send>>;

    async fn export_session(
        &self,
        request: Request<v1::ExportSessionRequest>,
    ) -> Result<Response<Self::ExportSessionStream>, Status> {
        let format = v1::ExportFormat::try_from(request.get_ref().format).unwrap_or(v1::ExportFormat::Unspecified);
        let name = match format {
            v1::ExportFormat::Unspecified => {
                return Err(Status::invalid_argument("format is unspecified: choose TUM, CSV, FHIR or MCAP"));
            }
            v1::ExportFormat::Tum => "tum",
            v1::ExportFormat::Csv => "csv",
            v1::ExportFormat::Fhir => "fhir",
            v1::ExportFormat::Mcap => "mcap",
        };
        let session = self.session(&request.get_ref().uid).await?;
        if format == v1::ExportFormat::Mcap && session.recording.is_none() {
            return Err(Status::failed_precondition(format!(
                "session {} was not recorded (its start did not ask for `record`): no MCAP to export",
                session.uid
            )));
        }
        self.audit(&request, &format!("export:{name}"), &session.uid, String::new()).await?;
        let (content_type, data) = match format {
            v1::ExportFormat::Mcap => {
                let path = session.recording.clone().unwrap_or_default();
                let data = tokio::fs::read(&path).await.map_err(|e| {
                    Status::failed_precondition(format!("the session's recording cannot be read ({e})"))
                })?;
                ("application/x-mcap", data)
            }
            _ => {
                let estimates = self.catalog.store().trajectory(&session.uid).await.map_err(store_error)?;
                match format {
                    v1::ExportFormat::Tum => ("text/plain", capsule_store::export::tum(&estimates).into_bytes()),
                    v1::ExportFormat::Csv => ("text/csv", capsule_store::export::csv(&estimates).into_bytes()),
                    _ => {
                        let bundle =
                            capsule_store::export::fhir_bundle(&session, &estimates, &self.catalog.inner.config.fhir);
                        let text = serde_json::to_vec_pretty(&bundle)
                            .map_err(|e| Status::internal(format!("the FHIR bundle did not serialize: {e}")))?;
                        ("application/fhir+json", text)
                    }
                }
            }
        };
        Ok(Response::new(Box::pin(Chunks { data, at: 0, content_type: Some(content_type.into()) })))
    }

    async fn delete_session(
        &self,
        request: Request<v1::DeleteSessionRequest>,
    ) -> Result<Response<v1::DeleteSessionResponse>, Status> {
        let session = self.session(&request.get_ref().uid).await?;
        let running_here =
            self.catalog.inner.live.lock().unwrap_or_else(PoisonError::into_inner).contains_key(session.uid.as_str());
        if running_here || session.status == StoreStatus::Running {
            return Err(Status::failed_precondition(format!(
                "session {} is running{}: delete it after it ends",
                session.uid,
                if running_here { "" } else { " (on another replica, or its replica stopped without ending it)" }
            )));
        }
        self.audit(&request, "delete", &session.uid, String::new()).await?;
        let recording_deleted = delete_session(&self.catalog, &session).await?;
        Ok(Response::new(v1::DeleteSessionResponse { recording_deleted }))
    }

    async fn list_audit(
        &self,
        request: Request<v1::ListAuditRequest>,
    ) -> Result<Response<v1::ListAuditResponse>, Status> {
        let r = request.get_ref();
        let identity = opt(checked_id("identity", &r.identity)?);
        let uid = opt(checked_id("uid", &r.uid)?);
        let from = unix_ns("from_unix_ns", r.from_unix_ns)?.unwrap_or(0);
        let limit = r.limit;
        self.audit(&request, "audit", uid.as_deref().unwrap_or(""), String::new()).await?;
        let records = self
            .catalog
            .store()
            .audit_log(from, identity.as_deref(), uid.as_deref(), limit)
            .await
            .map_err(store_error)?;
        Ok(Response::new(v1::ListAuditResponse {
            records: records
                .into_iter()
                .map(|e| v1::AuditRecord {
                    at_unix_ns: u64::try_from(e.at_ns).unwrap_or(0),
                    identity: e.identity,
                    action: e.action,
                    uid: e.target,
                    detail: e.detail,
                })
                .collect(),
        }))
    }
}

/// Deletes a session's rows and its recording (only a file inside the data directory);
/// whether a recording was deleted.
async fn delete_session(catalog: &Catalog, session: &SessionInfo) -> Result<bool, Status> {
    let mut recording_deleted = false;
    if let Some(path) = &session.recording {
        let path = Path::new(path);
        let inside = match (path.canonicalize(), catalog.inner.config.data_dir.canonicalize()) {
            (Ok(p), Ok(d)) => p.starts_with(d),
            _ => false,
        };
        if inside {
            match tokio::fs::remove_file(path).await {
                Ok(()) => recording_deleted = true,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    return Err(Status::internal(format!(
                        "the session's recording could not be deleted ({e}); nothing was deleted"
                    )));
                }
            }
        }
    }
    catalog.store().delete(&session.uid).await.map_err(store_error)?;
    Ok(recording_deleted)
}

async fn maintain(inner: std::sync::Weak<Inner>, gauges: StoreGauges) {
    use std::sync::atomic::Ordering::Relaxed;
    let mut tick = 0u32;
    loop {
        tokio::time::sleep(MAINTENANCE_INTERVAL).await;
        let Some(inner) = inner.upgrade() else { return };
        let stats = inner.journal.stats();
        gauges.pending.set(i64::try_from(stats.pending.load(Relaxed)).unwrap_or(i64::MAX));
        gauges.dropped.set(i64::try_from(stats.dropped.load(Relaxed)).unwrap_or(i64::MAX));
        gauges.failed_batches.set(i64::try_from(stats.failures.load(Relaxed)).unwrap_or(i64::MAX));
        tick = tick.wrapping_add(1);
        if let Some(keep) = inner.config.retention
            && tick % RETENTION_EVERY == 1
        {
            let catalog = Catalog { inner: inner.clone() };
            if let Err(e) = sweep(&catalog, keep).await {
                tracing::warn!(error = %e.message(), "retention sweep failed; retried next hour");
            }
        }
    }
}

/// Renews this replica's lease every third of it and marks the running sessions of replicas
/// whose lease expired `interrupted`; off the sessions' path (a database that does not answer
/// delays only this task; each call is bounded by the pool's acquire timeout).
async fn keep_lease(inner: std::sync::Weak<Inner>, lease: Duration) {
    let every = (lease / 3).max(Duration::from_millis(10));
    let mut failing = false;
    loop {
        let Some(strong) = inner.upgrade() else { return };
        let store = strong.store.clone();
        let replica = strong.config.replica.clone();
        drop(strong);
        let result = async {
            store.heartbeat(&replica, capsule_store::now_ns(), lease).await?;
            store.interrupt_expired(capsule_store::now_ns()).await
        }
        .await;
        match result {
            Ok(n) => {
                if n > 0 {
                    tracing::warn!(sessions = n, "sessions of replicas whose lease expired marked interrupted");
                }
                if failing {
                    tracing::info!("the replica's lease is renewed again");
                }
                failing = false;
            }
            Err(e) => {
                if !failing {
                    tracing::warn!(error = %e, "the replica's lease could not be renewed (sessions go on)");
                }
                failing = true;
            }
        }
        tokio::time::sleep(every).await;
    }
}

/// Deletes the sessions that ended more than `keep` ago (the retention policy).
pub async fn sweep(catalog: &Catalog, keep: Duration) -> Result<usize, Status> {
    let before = capsule_store::now_ns().saturating_sub(i64::try_from(keep.as_nanos()).unwrap_or(i64::MAX));
    let mut deleted = 0;
    loop {
        let expired = catalog.store().ended_before(before, 100).await.map_err(store_error)?;
        if expired.is_empty() {
            return Ok(deleted);
        }
        for s in &expired {
            let entry = AuditEntry {
                at_ns: capsule_store::now_ns(),
                identity: "retention-policy".into(),
                action: "retention-delete".into(),
                target: s.uid.clone(),
                detail: format!("ended more than {} days ago", keep.as_secs() / 86_400),
            };
            catalog.store().audit(&entry).await.map_err(store_error)?;
            delete_session(catalog, s).await?;
            deleted += 1;
        }
    }
}
