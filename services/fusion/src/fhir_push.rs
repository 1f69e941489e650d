//! Pushes each ended session to the hospital's FHIR server (`--fhir-url`): the session's HL7
//! FHIR R4 **transaction** Bundle (capsule-store's `export::fhir_transaction`: Procedure,
//! summary Observation, DocumentReference with the trajectory, each created only if none with
//! the store's uid exists, so a retry never duplicates) is POSTed to the server's base URL.
//!
//! Off the sessions' path: a session's end only hands its uid to a bounded queue
//! ([`PUSH_QUEUE`]; full: the push is dropped, counted and logged without identifiers). One
//! task takes them in order, waits until the journal has written the session's end (so the
//! bundle is complete; a database that is down delays only the pushes), and POSTs with a
//! bearer token read from `--fhir-token-file` at each push (rotation needs no restart). A
//! connection failure, a timeout, 408, 429 or a 5xx is retried with a backoff (1 s doubling
//! to 60 s, [`PushConfig::attempts`] attempts); any other answer is final. Every outcome is
//! written to the audit trail (identity `fhir-push`, action `fhir-push`, the session's uid,
//! the outcome and the attempts) and counted in `fusion_fhir_pushes_total{outcome}` (`pushed`,
//! `failed`, `dropped`). Patient identifiers go only into the bundle, never into a
//! log line or the audit detail.
//!
//! `https://` URLs are verified against `--fhir-ca` (else the system's CA bundle); `http://`
//! is accepted for a loopback host only, unless `--insecure`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use capsule_service::metrics::{Counter, Registry};
use capsule_store::AuditEntry;
use tokio::sync::mpsc;

use crate::catalog::Catalog;

/// Ended sessions waiting to be pushed; past it a push is dropped (and counted).
pub const PUSH_QUEUE: usize = 1024;
/// Default attempts per session.
pub const DEFAULT_ATTEMPTS: u32 = 6;
/// Largest answer body read (the answer's status decides; the body is only drained).
const MAX_ANSWER_BYTES: usize = 256 * 1024;
/// The identity the pushes are audited under.
pub const PUSH_IDENTITY: &str = "fhir-push";

/// Where and how to push.
#[derive(Debug, Clone)]
pub struct PushConfig {
    /// The FHIR server's base URL (the transaction is POSTed to it).
    pub url: String,
    /// A file holding the bearer token (read at each push); `None`: no Authorization header.
    pub token_file: Option<PathBuf>,
    /// The CA that signs the server's certificate (`None`: the system's bundle).
    pub ca: Option<PathBuf>,
    /// Plain `http://` to a host other than loopback allowed.
    pub insecure: bool,
    /// Attempts per session (at least 1).
    pub attempts: u32,
    /// The first retry's wait, doubling up to `retry_max`.
    pub retry_min: Duration,
    pub retry_max: Duration,
    /// Time for one attempt (connect, send, answer).
    pub timeout: Duration,
}

impl PushConfig {
    /// The defaults for `url`.
    pub fn new(url: impl Into<String>) -> Self {
        Self {
            url: url.into(),
            token_file: None,
            ca: None,
            insecure: false,
            attempts: DEFAULT_ATTEMPTS,
            retry_min: Duration::from_secs(1),
            retry_max: Duration::from_secs(60),
            timeout: Duration::from_secs(30),
        }
    }
}

/// The parts of the URL a push needs.
#[derive(Debug, Clone)]
struct Target {
    https: bool,
    host: String,
    port: u16,
    authority: String,
    path: String,
}

fn is_loopback_host(host: &str) -> bool {
    let bare = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost") || bare.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

fn parse_url(url: &str, insecure: bool) -> Result<Target, String> {
    let bad = |reason: &str| format!("--fhir-url {url:?} {reason}");
    let uri: hyper::Uri = url.parse().map_err(|e| bad(&format!("is not a URL ({e})")))?;
    let https = match uri.scheme_str() {
        Some("https") => true,
        Some("http") => false,
        _ => return Err(bad("must start with https:// (or http:// to a loopback address)")),
    };
    let authority = uri.authority().ok_or_else(|| bad("names no host"))?;
    if authority.as_str().contains('@') {
        return Err(bad("carries credentials (user@host): give the token with --fhir-token-file"));
    }
    let host = authority.host().to_string();
    if host.is_empty() {
        return Err(bad("names no host"));
    }
    if !https && !insecure && !is_loopback_host(&host) {
        return Err(bad(
            "is plaintext to a host other than loopback: the bundle holds patient data; use https:// (or \
             --insecure behind a TLS proxy)",
        ));
    }
    let port = authority.port_u16().unwrap_or(if https { 443 } else { 80 });
    let path = uri.path_and_query().map_or("/", |p| p.as_str()).to_string();
    Ok(Target { https, host, port, authority: authority.as_str().to_string(), path })
}

const SYSTEM_CA_BUNDLES: [&str; 4] = [
    "/etc/ssl/certs/ca-certificates.crt",
    "/etc/pki/tls/certs/ca-bundle.crt",
    "/etc/ssl/cert.pem",
    "/etc/ssl/ca-bundle.pem",
];

fn tls_connector(ca: Option<&std::path::Path>) -> Result<tokio_rustls::TlsConnector, String> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject as _;
    let path = match ca {
        Some(p) => p.to_path_buf(),
        None => std::env::var_os("SSL_CERT_FILE")
            .map(PathBuf::from)
            .or_else(|| SYSTEM_CA_BUNDLES.iter().map(PathBuf::from).find(|p| p.exists()))
            .ok_or("no system CA bundle found: give the FHIR server's CA with --fhir-ca")?,
    };
    let pem = std::fs::read(&path).map_err(|e| format!("--fhir-ca: cannot read {}: {e}", path.display()))?;
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_slice_iter(&pem) {
        let cert = cert.map_err(|e| format!("--fhir-ca {}: {e}", path.display()))?;
        let _ = roots.add(cert);
    }
    if roots.is_empty() {
        return Err(format!("--fhir-ca {} holds no usable CA certificate (PEM)", path.display()));
    }
    // ring, as everywhere in the cluster (capsule-service's tls.rs).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(tokio_rustls::TlsConnector::from(Arc::new(config)))
}

/// What the pusher did, for metrics and tests.
#[derive(Debug, Default)]
pub struct PushStats {
    /// Sessions the server took.
    pub pushed: AtomicU64,
    /// Sessions given up (final refusal or every attempt failed).
    pub failed: AtomicU64,
    /// Sessions not pushed because the queue was full.
    pub dropped: AtomicU64,
}

/// The same outcomes as Prometheus counters, `fusion_fhir_pushes_total{outcome}` (`pushed`,
/// `failed`, `dropped`); detached (counting into nothing) by default.
#[derive(Debug, Clone, Default)]
pub struct PushCounters {
    pub pushed: Counter,
    pub failed: Counter,
    pub dropped: Counter,
}

impl PushCounters {
    /// The counters, registered in `registry`.
    pub fn register(registry: &Registry) -> Self {
        let c = |outcome| {
            registry.counter_with_labels(
                "fhir_pushes_total",
                "Ended sessions pushed to --fhir-url, by outcome (pushed, failed: refused or every attempt failed, \
                 dropped: the queue was full).",
                &[("outcome", outcome)],
            )
        };
        Self { pushed: c("pushed"), failed: c("failed"), dropped: c("dropped") }
    }
}

/// The sending side: a session's end hands its uid over without waiting.
#[derive(Debug, Clone)]
pub struct Pusher {
    tx: mpsc::Sender<Arc<str>>,
    stats: Arc<PushStats>,
    counters: PushCounters,
}

impl Pusher {
    /// Checks the configuration (URL, CA) and starts the task; it ends when every `Pusher`
    /// clone is dropped (after the pushes queued).
    pub(crate) fn start(
        config: PushConfig,
        catalog: std::sync::Weak<crate::catalog::Inner>,
        counters: PushCounters,
    ) -> Result<Self, String> {
        let target = parse_url(&config.url, config.insecure)?;
        let tls = if target.https { Some(tls_connector(config.ca.as_deref())?) } else { None };
        let (tx, rx) = mpsc::channel(PUSH_QUEUE);
        let stats = Arc::new(PushStats::default());
        let client = Client { target, tls, config };
        tokio::spawn(run(client, catalog, rx, stats.clone(), counters.clone()));
        Ok(Self { tx, stats, counters })
    }

    /// Queues the ended session `uid`.
    pub fn ended(&self, uid: &Arc<str>) {
        if self.tx.try_send(uid.clone()).is_err() {
            self.stats.dropped.fetch_add(1, Ordering::Relaxed);
            self.counters.dropped.inc();
            tracing::warn!(uid = %uid, "FHIR push queue full: this session is not pushed (export it by hand)");
        }
    }

    /// The counters.
    pub fn stats(&self) -> &Arc<PushStats> {
        &self.stats
    }
}

struct Client {
    target: Target,
    tls: Option<tokio_rustls::TlsConnector>,
    config: PushConfig,
}

trait Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Send + Unpin {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Send + Unpin> Io for T {}

/// One attempt's failure: whether a retry may help, and why.
struct Failure {
    retry: bool,
    why: String,
}

impl Client {
    async fn connect(&self) -> Result<Box<dyn Io>, String> {
        let t = &self.target;
        let host = t.host.trim_start_matches('[').trim_end_matches(']');
        let addrs: Vec<std::net::SocketAddr> =
            tokio::net::lookup_host((host, t.port)).await.map_err(|e| format!("{host}: {e}"))?.collect();
        let mut last = format!("{host} resolves to no address");
        for addr in addrs {
            if !t.https && !self.config.insecure && !addr.ip().is_loopback() {
                continue;
            }
            match tokio::net::TcpStream::connect(addr).await {
                Ok(tcp) => {
                    let _ = tcp.set_nodelay(true);
                    let Some(tls) = &self.tls else { return Ok(Box::new(tcp)) };
                    let name = rustls::pki_types::ServerName::try_from(host.to_string())
                        .map_err(|e| format!("{host}: {e}"))?;
                    return tls
                        .connect(name, tcp)
                        .await
                        .map(|s| Box::new(s) as Box<dyn Io>)
                        .map_err(|e| format!("TLS: {e}"));
                }
                Err(e) => last = format!("{addr}: {e}"),
            }
        }
        Err(last)
    }

    async fn post(&self, body: Vec<u8>) -> Result<u16, Failure> {
        use http_body_util::BodyExt as _;
        let retry = |why: String| Failure { retry: true, why };
        let token = match &self.config.token_file {
            Some(path) => Some(
                std::fs::read_to_string(path)
                    .map_err(|e| retry(format!("cannot read the token file {}: {e}", path.display())))?
                    .trim()
                    .to_string(),
            ),
            None => None,
        };
        let io = self.connect().await.map_err(retry)?;
        let (mut sender, connection) = hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(io))
            .await
            .map_err(|e| retry(e.to_string()))?;
        let timeout = self.config.timeout;
        tokio::spawn(async move {
            let _ = tokio::time::timeout(timeout, connection).await;
        });
        let mut request = hyper::Request::post(self.target.path.as_str())
            .header(hyper::header::HOST, self.target.authority.as_str())
            .header(hyper::header::CONTENT_TYPE, "application/fhir+json")
            .header(hyper::header::ACCEPT, "application/fhir+json")
            .header(hyper::header::USER_AGENT, concat!("capsule-fusion/", env!("CARGO_PKG_VERSION")));
        if let Some(token) = token.filter(|t| !t.is_empty()) {
            request = request.header(hyper::header::AUTHORIZATION, format!("Bearer {token}"));
        }
        let request = request
            .body(http_body_util::Full::new(hyper::body::Bytes::from(body)))
            .map_err(|e| Failure { retry: false, why: e.to_string() })?;
        let response = sender.send_request(request).await.map_err(|e| retry(e.to_string()))?;
        let status = response.status().as_u16();
        // Drained (bounded) so the server sees its answer read; its content is not needed.
        let _ = http_body_util::Limited::new(response.into_body(), MAX_ANSWER_BYTES).collect().await;
        match status {
            200..=299 => Ok(status),
            408 | 429 | 500..=599 => Err(retry(format!("HTTP {status}"))),
            _ => Err(Failure { retry: false, why: format!("HTTP {status} (not retried)") }),
        }
    }
}

async fn run(
    client: Client,
    catalog: std::sync::Weak<crate::catalog::Inner>,
    mut rx: mpsc::Receiver<Arc<str>>,
    stats: Arc<PushStats>,
    counters: PushCounters,
) {
    while let Some(uid) = rx.recv().await {
        let Some(inner) = catalog.upgrade() else { return };
        let catalog = Catalog::from_inner(inner);
        let (outcome, ok) = push_one(&client, &catalog, &uid).await;
        if ok {
            stats.pushed.fetch_add(1, Ordering::Relaxed);
            counters.pushed.inc();
            tracing::info!(uid = %uid, outcome = %outcome, "session pushed to the FHIR server");
        } else {
            stats.failed.fetch_add(1, Ordering::Relaxed);
            counters.failed.inc();
            tracing::warn!(uid = %uid, outcome = %outcome, "session not pushed to the FHIR server");
        }
        let entry = AuditEntry {
            at_ns: capsule_store::now_ns(),
            identity: PUSH_IDENTITY.into(),
            action: "fhir-push".into(),
            target: uid.to_string(),
            detail: outcome,
        };
        if let Err(e) = catalog.store().audit(&entry).await {
            tracing::warn!(uid = %uid, error = %e, "the FHIR push's outcome could not be audited");
        }
    }
}

/// Pushes one session: the outcome's sentence and whether the server took it.
async fn push_one(client: &Client, catalog: &Catalog, uid: &str) -> (String, bool) {
    // The session's end and estimates are in the store once the journal has written them.
    if !catalog.flush().await {
        return ("the session store stopped before the session was written".into(), false);
    }
    let session = match catalog.store().get(uid).await {
        Ok(Some(s)) => s,
        Ok(None) => return ("the session is no longer in the store".into(), false),
        Err(e) => return (format!("reading the session: {e}"), false),
    };
    let estimates = match catalog.store().trajectory(uid).await {
        Ok(t) => t,
        Err(e) => return (format!("reading the trajectory: {e}"), false),
    };
    let bundle = capsule_store::export::fhir_transaction(&session, &estimates, catalog.fhir_systems());
    let body = match serde_json::to_vec(&bundle) {
        Ok(b) => b,
        Err(e) => return (format!("the bundle did not serialize: {e}"), false),
    };
    let attempts = client.config.attempts.max(1);
    let mut wait = client.config.retry_min;
    let mut last = String::new();
    for attempt in 1..=attempts {
        let result = tokio::time::timeout(client.config.timeout, client.post(body.clone()))
            .await
            .unwrap_or_else(|_| Err(Failure { retry: true, why: "timed out".into() }));
        match result {
            Ok(status) => return (format!("created: HTTP {status} (attempt {attempt} of {attempts})"), true),
            Err(f) => {
                last = f.why;
                if !f.retry {
                    return (format!("refused: {last} (attempt {attempt} of {attempts})"), false);
                }
                if attempt < attempts {
                    tracing::info!(uid, attempt, error = %last, "FHIR push failed; retrying");
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(client.config.retry_max);
                }
            }
        }
    }
    (format!("failed after {attempts} attempts: {last}"), false)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn only_https_or_loopback_http_unless_insecure() {
        assert!(parse_url("https://fhir.example.org/r4", false).is_ok());
        assert!(parse_url("http://127.0.0.1:8080/fhir", false).is_ok());
        assert!(parse_url("http://localhost/fhir", false).is_ok());
        let e = parse_url("http://fhir.example.org/r4", false).unwrap_err();
        assert!(e.contains("plaintext"), "{e}");
        assert!(parse_url("http://fhir.example.org/r4", true).is_ok());
        assert!(parse_url("ftp://x/", false).is_err());
        assert!(parse_url("https://user:pw@x/", false).unwrap_err().contains("credentials"));
    }
}
