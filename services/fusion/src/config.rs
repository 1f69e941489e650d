//! The service's typed configuration: clap derive with `env` fallbacks, defaults as constants.

use std::path::PathBuf;
use std::time::Duration;

use capsule_service::ServerArgs;

/// Default address of the preprocessing service (`capsule-preprocess --grpc-addr 127.0.0.1:50052`).
pub const DEFAULT_PREPROCESS_ADDR: &str = "http://127.0.0.1:50052";
/// Default address of the magnetic localization service (`capsule-magloc --grpc-addr 127.0.0.1:50053`).
pub const DEFAULT_MAGLOC_ADDR: &str = "http://127.0.0.1:50053";
/// Default model registry directory (bundles named by version, see `docs/model.md`).
pub const DEFAULT_MODELS_DIR: &str = "models";
/// Fusion's TLS settings towards its downstream services (the clap form of
/// `capsule_service::tls::ClientTls`).
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct DownstreamTlsArgs {
    /// CA certificate (PEM) the downstream services' certificates chain to.
    #[arg(long = "downstream-ca", env = "FUSION_DOWNSTREAM_CA")]
    pub ca: Option<PathBuf>,
    /// Fusion's client certificate (PEM) for downstream services requiring mutual TLS.
    #[arg(long = "downstream-cert", env = "FUSION_DOWNSTREAM_CERT", requires = "key")]
    pub cert: Option<PathBuf>,
    /// Its private key (PEM).
    #[arg(long = "downstream-key", env = "FUSION_DOWNSTREAM_KEY", requires = "cert")]
    pub key: Option<PathBuf>,
}

impl DownstreamTlsArgs {
    /// The client TLS settings (empty: plaintext).
    pub fn client_tls(&self) -> capsule_service::tls::ClientTls {
        capsule_service::tls::ClientTls {
            ca: self.ca.clone(),
            cert: self.cert.clone(),
            key: self.key.clone(),
            domain: None,
        }
    }
}

/// Default interval between scans of the model registry directory for new, changed and removed
/// bundles, milliseconds (0: only at start and on `Fusion.ReloadModels`).
pub const DEFAULT_MODELS_POLL_MS: u64 = 5_000;
/// Default largest number of bundles loaded at once: the newest by creation time are served,
/// older ones stand by unloaded (each costs its graphs and tract plans, tens of MB at most).
pub const DEFAULT_MAX_MODELS: usize = 8;
/// What a session naming no model gets (`--default-model`): the built-in `ekf-vo` (classical VO
/// and magnetic EKF), the lowest translation and rotation ATE measured on the ideal world's test
/// split (models/README.md, which also says where it loses).
pub const DEFAULT_MODEL: &str = crate::filter::CLASSICAL_VO;
/// The `--default-model` value that picks the newest network bundle.
pub const NEWEST_MODEL: &str = "newest";
/// The `--default-model` value that picks the EKF over the newest network bundle
/// (`<bundle>+ekf`; `magnetic-kalman` when no bundle is loaded).
pub const NEWEST_EKF_MODEL: &str = "newest+ekf";
/// Default directory recordings are written to (`<session_id>.mcap`).
pub const DEFAULT_DATA_DIR: &str = "recordings";
/// Default cap on concurrent `Localize` sessions; beyond it `RESOURCE_EXHAUSTED`.
pub const DEFAULT_MAX_SESSIONS: usize = 8;
/// Default capacity of a session's queue of frames forwarded to the preprocessing service.
pub const DEFAULT_FRAME_QUEUE: usize = 4;
/// Default capacity of a session's queue of Hall samples forwarded to the magnetic localizer.
pub const DEFAULT_SAMPLE_QUEUE: usize = 32;
/// Default capacity of a session's queue of estimates not yet sent to the client.
pub const DEFAULT_RESPONSE_QUEUE: usize = 16;
/// Default capacity of a session's queue of messages waiting to be written to its recording.
pub const DEFAULT_RECORD_QUEUE: usize = 64;
/// Default largest number of sessions' steps run in one batched model call.
pub const DEFAULT_MAX_BATCH: usize = 8;
/// Default number of model calls running at once (each on the blocking pool).
pub const DEFAULT_INFERENCE_JOBS: usize = 1;
/// Default time a `Localize` stream may take to send its `start` message, milliseconds.
pub const DEFAULT_START_TIMEOUT_MS: u64 = 10_000;
/// Default time a started `Localize` session may go without a message from its client,
/// milliseconds (0: no limit).
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = capsule_service::stream::DEFAULT_IDLE_TIMEOUT_MS;
/// Default time allowed to connect to a downstream service, milliseconds.
pub const DEFAULT_CONNECT_TIMEOUT_MS: u64 = 2_000;
/// Default HTTP/2 keep-alive interval (and timeout) towards downstream services, milliseconds:
/// a peer that stops answering is declared gone after about twice this.
pub const DEFAULT_KEEPALIVE_MS: u64 = 1_000;
/// Default age beyond which the latest valid magnetic fit no longer counts as recent at a
/// keyframe (the estimate is then `VISION_ONLY`), milliseconds.
pub const DEFAULT_MAGNETIC_TIMEOUT_MS: u64 = 500;
/// Default number of magnetic poses that may wait for the next keyframe before the oldest are
/// applied without waiting (bounds memory when the camera stream stalls): 10 s at 100 Hz.
pub const DEFAULT_MAX_PENDING_MAGNETIC: usize = 1024;
/// Default interval between checks of the downstream services' health, milliseconds (0: no
/// checks; the service then reports SERVING whatever their state).
pub const DEFAULT_DOWNSTREAM_HEALTH_MS: u64 = 1_000;
/// Default interval between flushes of a recording, milliseconds: an abrupt stop loses at most
/// this much of it.
pub const DEFAULT_RECORD_FLUSH_MS: u64 = 1_000;

/// `--store-url` value that turns the session store off.
pub const STORE_NONE: &str = "none";
/// Default per-subscriber buffer of `Sessions.WatchSession`, estimates.
pub const DEFAULT_WATCH_BUFFER: usize = 256;
/// Default `--foxglove-backlog`: messages queued per live-view client (about 1.5 s of a session's
/// frames, estimates and fits at 30 fps and 100 Hz; at most 256 frames' worth of memory), the
/// oldest dropped past it.
pub const DEFAULT_FOXGLOVE_BACKLOG: usize = 256;

/// Everything `capsule-fusion` is configured with.
#[derive(Debug, Clone, PartialEq, clap::Parser)]
#[command(
    name = "capsule-fusion",
    version,
    about = "Fusion gRPC service (capsule.v1.Fusion): the cluster's client entry point"
)]
pub struct Config {
    #[command(flatten)]
    pub server: ServerArgs,
    /// The preprocessing service (`capsule.v1.Preprocess`): a URL, a comma-separated list of
    /// URLs (one per replica), and/or `dns:///HOST:PORT`, a name (a headless Service) whose
    /// addresses are its replicas, resolved again every `--downstream-resolve-ms`. Each session
    /// goes to the replica with the fewest sessions, and moves to another if its replica fails.
    #[arg(long, env = "FUSION_PREPROCESS_ADDR", default_value = DEFAULT_PREPROCESS_ADDR)]
    pub preprocess_addr: String,
    /// The magnetic localization service (`capsule.v1.MagneticLocalizer`), written as
    /// `--preprocess-addr`.
    #[arg(long, env = "FUSION_MAGLOC_ADDR", default_value = DEFAULT_MAGLOC_ADDR)]
    pub magloc_addr: String,
    /// Interval between resolutions of the `dns:///` downstream names, milliseconds (0: resolved
    /// once, at start).
    #[arg(long, env = "FUSION_DOWNSTREAM_RESOLVE_MS", default_value_t = crate::balance::DEFAULT_RESOLVE_MS)]
    pub downstream_resolve_ms: u64,
    /// Model registry directory: one bundle directory per version (`--default-model` picks
    /// what a session naming none gets).
    #[arg(long, env = "FUSION_MODELS_DIR", default_value = DEFAULT_MODELS_DIR)]
    pub models_dir: PathBuf,
    /// Interval between scans of `--models-dir`, milliseconds: a bundle published into it (the
    /// trainer's atomic rename, or a copy once its files are complete and stopped changing) is
    /// loaded and served to new sessions without a restart; a removed one is no longer offered
    /// to new sessions (running sessions keep theirs). 0: only at start and on
    /// `Fusion.ReloadModels`.
    #[arg(long, env = "FUSION_MODELS_POLL_MS", default_value_t = DEFAULT_MODELS_POLL_MS)]
    pub models_poll_ms: u64,
    /// Bundles loaded at once: the newest (by creation time) are served, older valid ones stand
    /// by unloaded (a fixed `--default-model` bundle is always kept).
    #[arg(long, env = "FUSION_MAX_MODELS", default_value_t = DEFAULT_MAX_MODELS)]
    pub max_models: usize,
    /// The model a session gets when its start names none: a bundle version, `ekf-vo` (the
    /// classical VO, run by the preprocessing service, in an EKF with the magnetic fits),
    /// `magnetic-kalman` (the built-in Kalman filter over the fits, no vision), `<bundle>+ekf`,
    /// or `newest` (the newest fusion bundle, else the newest DVO bundle, else
    /// `magnetic-kalman`). The default is `ekf-vo`: on the ideal world's held-out sessions the
    /// lowest translation and rotation ATE measured, in the clinical world below the Kalman
    /// filter in both (models/README.md, with the sessions where it loses); it costs the
    /// preprocessing service the VO's time per frame (BENCHMARKS.md).
    #[arg(long, env = "FUSION_DEFAULT_MODEL", default_value = DEFAULT_MODEL)]
    pub default_model: String,
    /// Directory recorded sessions are written to, as `<session_id>.mcap`.
    #[arg(long, env = "FUSION_DATA_DIR", default_value = DEFAULT_DATA_DIR)]
    pub data_dir: PathBuf,
    /// Concurrent `Localize` sessions allowed; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "FUSION_MAX_SESSIONS", default_value_t = DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Concurrent `Localize` sessions one authenticated identity (`--auth-tokens`) may hold;
    /// more get RESOURCE_EXHAUSTED naming the identity (0: only `--max-sessions` applies).
    #[arg(long, env = "FUSION_MAX_SESSIONS_PER_IDENTITY", default_value_t = 0)]
    pub max_sessions_per_identity: usize,
    /// Frames queued per session towards the preprocessing service before the session stops
    /// reading its client.
    #[arg(long, env = "FUSION_FRAME_QUEUE", default_value_t = DEFAULT_FRAME_QUEUE)]
    pub frame_queue: usize,
    /// Hall samples queued per session towards the magnetic localizer before the session stops
    /// reading its client.
    #[arg(long, env = "FUSION_SAMPLE_QUEUE", default_value_t = DEFAULT_SAMPLE_QUEUE)]
    pub sample_queue: usize,
    /// Estimates queued per session before the session stops reading its downstream results.
    #[arg(long, env = "FUSION_RESPONSE_QUEUE", default_value_t = DEFAULT_RESPONSE_QUEUE)]
    pub response_queue: usize,
    /// Messages queued per recorded session before the session waits for the disk.
    #[arg(long, env = "FUSION_RECORD_QUEUE", default_value_t = DEFAULT_RECORD_QUEUE)]
    pub record_queue: usize,
    /// Largest number of sessions whose steps run in one model call (1: no batching). Batches
    /// form only from steps already waiting; no step waits for a batch to fill.
    #[arg(long, env = "FUSION_MAX_BATCH", default_value_t = DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Model calls running at once, on the blocking pool.
    #[arg(long, env = "FUSION_INFERENCE_JOBS", default_value_t = DEFAULT_INFERENCE_JOBS)]
    pub inference_jobs: usize,
    /// Time a `Localize` stream may take to send `start`, milliseconds.
    #[arg(long, env = "FUSION_START_TIMEOUT_MS", default_value_t = DEFAULT_START_TIMEOUT_MS)]
    pub start_timeout_ms: u64,
    /// Time a started `Localize` session may go without a message from its client (frame,
    /// sample or end), milliseconds; then it ends with DEADLINE_EXCEEDED, its downstream streams
    /// close and its slot is freed (0: no limit).
    #[arg(long, env = "FUSION_IDLE_TIMEOUT_MS", default_value_t = DEFAULT_IDLE_TIMEOUT_MS)]
    pub idle_timeout_ms: u64,
    /// Time allowed to connect to a downstream service, milliseconds.
    #[arg(long, env = "FUSION_CONNECT_TIMEOUT_MS", default_value_t = DEFAULT_CONNECT_TIMEOUT_MS)]
    pub connect_timeout_ms: u64,
    /// HTTP/2 keep-alive interval and timeout towards downstream services, milliseconds.
    #[arg(long, env = "FUSION_KEEPALIVE_MS", default_value_t = DEFAULT_KEEPALIVE_MS)]
    pub keepalive_ms: u64,
    /// File holding the bearer token fusion presents to preprocess and magloc (first line).
    /// Unset: each session passes its client's own `authorization` on.
    #[arg(long, env = "FUSION_DOWNSTREAM_TOKEN_FILE")]
    pub downstream_token_file: Option<PathBuf>,
    /// TLS towards preprocess and magloc (their URLs then `https://`): the CA their
    /// certificates chain to, and fusion's client certificate and key for mutual TLS.
    #[command(flatten)]
    pub downstream_tls: DownstreamTlsArgs,
    /// Interval between health checks of the preprocessing and magnetic localization services,
    /// milliseconds: while either does not answer SERVING, this service reports NOT_SERVING
    /// (0 disables the checks).
    #[arg(long, env = "FUSION_DOWNSTREAM_HEALTH_MS", default_value_t = DEFAULT_DOWNSTREAM_HEALTH_MS)]
    pub downstream_health_ms: u64,
    /// Age beyond which the latest valid magnetic fit is not recent at a keyframe (the estimate
    /// is VISION_ONLY), milliseconds.
    #[arg(long, env = "FUSION_MAGNETIC_TIMEOUT_MS", default_value_t = DEFAULT_MAGNETIC_TIMEOUT_MS)]
    pub magnetic_timeout_ms: u64,
    /// Magnetic poses that may wait for the next keyframe before the oldest are applied anyway.
    #[arg(long, env = "FUSION_MAX_PENDING_MAGNETIC", default_value_t = DEFAULT_MAX_PENDING_MAGNETIC)]
    pub max_pending_magnetic: usize,
    /// Interval between flushes of a recording, milliseconds (at most 1000).
    #[arg(long, env = "FUSION_RECORD_FLUSH_MS", default_value_t = DEFAULT_RECORD_FLUSH_MS)]
    pub record_flush_ms: u64,
    /// Also answer every frame that is not a keyframe, with the latest pose (`keyframe` false in
    /// the estimate), so a client gets a pose at the camera's rate.
    #[arg(long, env = "FUSION_ESTIMATE_EVERY_FRAME", default_value_t = false)]
    pub estimate_every_frame: bool,
    /// Ask the magnetic localizer for a checkpoint of each session's `Track` stream at every
    /// keyframe (`true` or `false`): a resume snapshot carries it and a magloc failover
    /// restores it, so that both continue the stream exactly, its self-calibration included.
    /// Off: both replay the last well-fitted sample (the tracker's prior only), and a resume
    /// does not send a snapshot's checkpoint either. Turn it off while magloc replicas older
    /// than the checkpoint request still serve (they end a stream that sends one, and would
    /// start a resumed stream fresh, ignoring its state).
    #[arg(long, env = "FUSION_MAGLOC_CHECKPOINTS", default_value_t = true, action = clap::ArgAction::Set)]
    pub magloc_checkpoints: bool,
    /// The session store `capsule.v1.Sessions` serves (every session, its estimates, the audit
    /// trail): `sqlite://PATH`, `postgres://USER@HOST/DB` (several replicas sharing one), or
    /// `none`. Empty: `sqlite://<data-dir>/sessions.db`.
    #[arg(long, env = "FUSION_STORE_URL", default_value = "")]
    pub store_url: String,
    /// Store writes held in memory while the database is slow or down; past it, estimates are
    /// dropped (counted in `fusion_store_dropped_writes`), starts and ends kept.
    #[arg(long, env = "FUSION_STORE_SPOOL", default_value_t = capsule_store::journal::DEFAULT_SPOOL)]
    pub store_spool: usize,
    /// Estimates buffered per `WatchSession` subscriber; one falling further behind is ended
    /// with DATA_LOSS (the session never waits for it).
    #[arg(long, env = "FUSION_WATCH_BUFFER", default_value_t = DEFAULT_WATCH_BUFFER)]
    pub watch_buffer: usize,
    /// Ended sessions older than this many days are deleted with their recordings, hourly
    /// (0: kept until deleted).
    #[arg(long, env = "FUSION_RETENTION_DAYS", default_value_t = 0)]
    pub retention_days: u32,
    /// The identifier system of the patient ids clients send, for the FHIR export.
    #[arg(long, env = "FUSION_FHIR_PATIENT_SYSTEM", default_value = capsule_store::export::DEFAULT_PATIENT_SYSTEM)]
    pub fhir_patient_system: String,
    /// The identifier system of the procedure ids clients send, for the FHIR export.
    #[arg(long, env = "FUSION_FHIR_PROCEDURE_SYSTEM", default_value = capsule_store::export::DEFAULT_PROCEDURE_SYSTEM)]
    pub fhir_procedure_system: String,
    /// Serve `capsule.v1.Sessions` also as HTTP/JSON with server-sent events on this address
    /// (plaintext: loopback, or behind a TLS proxy with `--insecure`); unset: off.
    #[arg(long, env = "FUSION_HTTP_ADDR")]
    pub http_addr: Option<std::net::SocketAddr>,
    /// This replica's name in the store (default: the host name and the process id).
    #[arg(long, env = "FUSION_REPLICA", default_value = "")]
    pub replica: String,
    /// Keep a snapshot of every session here at each keyframe, so that its client can resume
    /// it on any replica sharing the directory after this one dies (a volume shared by the
    /// replicas; see `Fusion.Localize` and the README). Unset: sessions get no resume token
    /// and a resume is refused.
    #[arg(long, env = "FUSION_RESUME_DIR")]
    pub resume_dir: Option<PathBuf>,
    /// Time a session's snapshot is kept after its last keyframe, seconds: past it the session
    /// can no longer be resumed and its snapshot is removed (a session that ends cleanly has
    /// its snapshot removed at once).
    #[arg(long, env = "FUSION_RESUME_TTL_S", default_value_t = crate::resume::DEFAULT_RESUME_TTL_S)]
    pub resume_ttl_s: u64,
    /// Largest session snapshot written or read, bytes (the anchor frame is most of it);
    /// a larger one is not written (counted in `fusion_resume_snapshot_errors_total`).
    #[arg(long, env = "FUSION_RESUME_MAX_BYTES", default_value_t = crate::resume::DEFAULT_RESUME_MAX_BYTES)]
    pub resume_max_bytes: usize,
    /// The replica's lease in the store, ms: renewed every third of it; a replica that has not
    /// renewed it for this long is taken as dead and its running sessions are marked
    /// `interrupted` by the others (and by itself if it restarts under the same name). The
    /// replicas' clocks must agree to well within it. 0: no lease (sessions of a replica that
    /// dies stay `running`).
    #[arg(long, env = "FUSION_STORE_LEASE_MS", default_value_t = DEFAULT_STORE_LEASE_MS)]
    pub store_lease_ms: u64,
    /// Push each ended session's FHIR R4 transaction Bundle to this FHIR server base URL
    /// (https://, or http:// to loopback unless --insecure), retried with a backoff, audited.
    #[arg(long, env = "FUSION_FHIR_URL")]
    pub fhir_url: Option<String>,
    /// A file holding the bearer token for --fhir-url (read at each push).
    #[arg(long, env = "FUSION_FHIR_TOKEN_FILE", requires = "fhir_url")]
    pub fhir_token_file: Option<PathBuf>,
    /// The CA certificate (PEM) of --fhir-url's server (default: the system's CA bundle).
    #[arg(long, env = "FUSION_FHIR_CA", requires = "fhir_url")]
    pub fhir_ca: Option<PathBuf>,
    /// Live view: serve every running session (camera, estimated pose, magnetic fits) to the
    /// Foxglove app on this address, protocol `Foxglove WebSocket` (`ws://HOST:PORT`; port 0: a
    /// free one, logged). Unset: off. The protocol has NO authentication and no TLS here: anyone
    /// who reaches the port sees every session's video, so an address other than loopback is
    /// refused unless --insecure; a hospital deployment keeps it on loopback and lets clinicians
    /// in through an authenticated proxy or port-forward. Topics carry the session id only.
    #[arg(long, env = "FUSION_FOXGLOVE_ADDR")]
    pub foxglove_addr: Option<std::net::SocketAddr>,
    /// Messages queued per live-view client; a slow client loses the oldest past it (sessions
    /// never wait for a live-view client).
    #[arg(long, env = "FUSION_FOXGLOVE_BACKLOG", default_value_t = DEFAULT_FOXGLOVE_BACKLOG)]
    pub foxglove_backlog: usize,
}

/// Default `--store-lease-ms`.
pub const DEFAULT_STORE_LEASE_MS: u64 = 30_000;

impl Default for Config {
    fn default() -> Self {
        Self {
            server: ServerArgs::default(),
            preprocess_addr: DEFAULT_PREPROCESS_ADDR.into(),
            magloc_addr: DEFAULT_MAGLOC_ADDR.into(),
            downstream_resolve_ms: crate::balance::DEFAULT_RESOLVE_MS,
            models_dir: PathBuf::from(DEFAULT_MODELS_DIR),
            models_poll_ms: DEFAULT_MODELS_POLL_MS,
            max_models: DEFAULT_MAX_MODELS,
            default_model: DEFAULT_MODEL.into(),
            data_dir: PathBuf::from(DEFAULT_DATA_DIR),
            max_sessions: DEFAULT_MAX_SESSIONS,
            max_sessions_per_identity: 0,
            frame_queue: DEFAULT_FRAME_QUEUE,
            sample_queue: DEFAULT_SAMPLE_QUEUE,
            response_queue: DEFAULT_RESPONSE_QUEUE,
            record_queue: DEFAULT_RECORD_QUEUE,
            max_batch: DEFAULT_MAX_BATCH,
            inference_jobs: DEFAULT_INFERENCE_JOBS,
            start_timeout_ms: DEFAULT_START_TIMEOUT_MS,
            idle_timeout_ms: DEFAULT_IDLE_TIMEOUT_MS,
            connect_timeout_ms: DEFAULT_CONNECT_TIMEOUT_MS,
            keepalive_ms: DEFAULT_KEEPALIVE_MS,
            downstream_token_file: None,
            downstream_tls: DownstreamTlsArgs::default(),
            downstream_health_ms: DEFAULT_DOWNSTREAM_HEALTH_MS,
            magnetic_timeout_ms: DEFAULT_MAGNETIC_TIMEOUT_MS,
            max_pending_magnetic: DEFAULT_MAX_PENDING_MAGNETIC,
            record_flush_ms: DEFAULT_RECORD_FLUSH_MS,
            estimate_every_frame: false,
            magloc_checkpoints: true,
            store_url: String::new(),
            store_spool: capsule_store::journal::DEFAULT_SPOOL,
            watch_buffer: DEFAULT_WATCH_BUFFER,
            retention_days: 0,
            fhir_patient_system: capsule_store::export::DEFAULT_PATIENT_SYSTEM.into(),
            fhir_procedure_system: capsule_store::export::DEFAULT_PROCEDURE_SYSTEM.into(),
            replica: String::new(),
            http_addr: None,
            resume_dir: None,
            resume_ttl_s: crate::resume::DEFAULT_RESUME_TTL_S,
            resume_max_bytes: crate::resume::DEFAULT_RESUME_MAX_BYTES,
            store_lease_ms: DEFAULT_STORE_LEASE_MS,
            fhir_url: None,
            fhir_token_file: None,
            fhir_ca: None,
            foxglove_addr: None,
            foxglove_backlog: DEFAULT_FOXGLOVE_BACKLOG,
        }
    }
}

impl Config {
    /// The session store's settings; `None` with `--store-url none`.
    pub fn catalog(&self) -> Option<crate::catalog::CatalogConfig> {
        if self.store_url == STORE_NONE {
            return None;
        }
        let url = if self.store_url.is_empty() {
            capsule_store::Store::default_url(&self.data_dir)
        } else {
            self.store_url.clone()
        };
        let replica = if self.replica.is_empty() {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_else(|_| "fusion".into());
            format!("{host}:{}", std::process::id())
        } else {
            self.replica.clone()
        };
        Some(crate::catalog::CatalogConfig {
            url,
            journal: capsule_store::JournalConfig { spool: self.store_spool, ..Default::default() },
            watch_buffer: self.watch_buffer,
            retention: (self.retention_days > 0).then(|| Duration::from_secs(u64::from(self.retention_days) * 86_400)),
            fhir: capsule_store::export::FhirSystems {
                patient: self.fhir_patient_system.clone(),
                procedure: self.fhir_procedure_system.clone(),
            },
            replica,
            data_dir: self.data_dir.clone(),
            lease: (self.store_lease_ms > 0).then(|| Duration::from_millis(self.store_lease_ms)),
            fhir_push: self.fhir_url.as_ref().map(|url| crate::fhir_push::PushConfig {
                token_file: self.fhir_token_file.clone(),
                ca: self.fhir_ca.clone(),
                insecure: self.server.insecure,
                ..crate::fhir_push::PushConfig::new(url.clone())
            }),
        })
    }

    /// Loopback, any free port, metrics on, with the given downstream URLs (`http://host:port`)
    /// and model registry directory: what tests and the all-in-one `capsule` binary use.
    /// Recordings go to `<models_dir>/../recordings` unless `data_dir` is changed.
    pub fn for_tests(preprocess_addr: impl Into<String>, magloc_addr: impl Into<String>, models_dir: PathBuf) -> Self {
        let data_dir = models_dir.parent().map(|p| p.join(DEFAULT_DATA_DIR)).unwrap_or_else(|| DEFAULT_DATA_DIR.into());
        Self {
            server: ServerArgs::loopback_any_port(true),
            preprocess_addr: preprocess_addr.into(),
            magloc_addr: magloc_addr.into(),
            models_dir,
            data_dir,
            // The tests' sessions naming no model exercise the network path.
            default_model: NEWEST_MODEL.into(),
            // Tests that use the store set it (a shared models directory must not collect one).
            store_url: STORE_NONE.into(),
            ..Self::default()
        }
    }

    /// Checks what clap cannot; the message names the option.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("max_sessions", self.max_sessions),
            ("frame_queue", self.frame_queue),
            ("sample_queue", self.sample_queue),
            ("response_queue", self.response_queue),
            ("record_queue", self.record_queue),
            ("max_batch", self.max_batch),
            ("inference_jobs", self.inference_jobs),
            ("max_pending_magnetic", self.max_pending_magnetic),
            ("store_spool", self.store_spool),
            ("watch_buffer", self.watch_buffer),
            ("max_models", self.max_models),
            ("foxglove_backlog", self.foxglove_backlog),
        ];
        for (name, value) in positive {
            if value == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        if !(1..=1000).contains(&self.record_flush_ms) {
            return Err(format!(
                "record_flush_ms must be in 1..=1000 (an abrupt stop may lose at most a second), got {}",
                self.record_flush_ms
            ));
        }
        if let Some(addr) = self.foxglove_addr
            && !addr.ip().is_loopback()
            && !self.server.insecure
        {
            return Err(format!(
                "--foxglove-addr {addr} is not a loopback address, and the Foxglove WebSocket protocol has no \
                 authentication (anyone reaching the port would see every session): serve it on loopback and let \
                 clinicians in through an authenticated proxy or port-forward, or pass --insecure if one is in front"
            ));
        }
        for (name, spec) in [("preprocess_addr", &self.preprocess_addr), ("magloc_addr", &self.magloc_addr)] {
            crate::balance::parse_targets(spec).map_err(|e| {
                format!(
                    "{name} must be URLs such as http://127.0.0.1:50052 or dns:///HOST:PORT (comma-separated), got \
                     {spec:?}: {e}"
                )
            })?;
        }
        Ok(())
    }

    /// The start timeout.
    pub fn start_timeout(&self) -> Duration {
        Duration::from_millis(self.start_timeout_ms)
    }

    /// The idle timeout of a started session (zero: no limit).
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_millis(self.idle_timeout_ms)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::Parser as _;

    use super::*;

    #[test]
    fn defaults_match_the_constants_and_validate() {
        let parsed = Config::try_parse_from(["capsule-fusion"]).unwrap();
        assert_eq!(parsed, Config::default());
        assert!(parsed.validate().is_ok());
        let parsed = Config::try_parse_from([
            "capsule-fusion",
            "--max-sessions",
            "3",
            "--magloc-addr",
            "http://10.0.0.1:9000",
            "--models-dir",
            "/tmp/m",
            "--idle-timeout-ms",
            "250",
        ])
        .unwrap();
        assert_eq!(parsed.max_sessions, 3);
        assert_eq!(parsed.idle_timeout(), Duration::from_millis(250));
        assert_eq!(parsed.magloc_addr, "http://10.0.0.1:9000");
        assert_eq!(parsed.models_dir, PathBuf::from("/tmp/m"));
        let bad = Config { record_flush_ms: 5000, ..Config::default() };
        assert!(bad.validate().unwrap_err().contains("record_flush_ms"));
        let bad = Config { frame_queue: 0, ..Config::default() };
        assert!(bad.validate().unwrap_err().contains("frame_queue"));
        let bad = Config { magloc_addr: "localhost".into(), ..Config::default() };
        assert!(bad.validate().unwrap_err().contains("magloc_addr"));
    }

    #[test]
    fn the_live_view_stays_on_loopback_unless_insecure() {
        let parsed = Config::try_parse_from(["capsule-fusion", "--foxglove-addr", "127.0.0.1:0"]).unwrap();
        assert_eq!(parsed.foxglove_addr, Some("127.0.0.1:0".parse().unwrap()));
        assert!(parsed.validate().is_ok());
        let open = Config::try_parse_from(["capsule-fusion", "--foxglove-addr", "0.0.0.0:8765"]).unwrap();
        assert!(open.validate().unwrap_err().contains("--foxglove-addr"));
        let mut open = open;
        open.server.insecure = true;
        assert!(open.validate().is_ok());
        let bad = Config { foxglove_backlog: 0, ..Config::default() };
        assert!(bad.validate().unwrap_err().contains("foxglove_backlog"));
    }
}
