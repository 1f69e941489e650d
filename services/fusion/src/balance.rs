//! Fusion's downstream endpoints: every replica of a downstream service (preprocess, magloc),
//! one channel each, and the choice of a replica per **session**.
//!
//! A downstream address (`--preprocess-addr`, `--magloc-addr`) is a comma-separated list of
//! targets, each a URL (`http://10.0.0.5:50052`, `https://...` with client TLS) or a DNS name
//! of a headless Kubernetes Service, `dns:///preprocess.capsule.svc:50052`, whose A and AAAA
//! records are resolved again every `--downstream-resolve-ms` (each address a replica). Why not
//! tonic's balanced channel (`Channel::balance_channel`): it balances each *request* over the
//! connections, so a session's two long streams land wherever its pending-request count says,
//! unseen by fusion; a session must know its replica to reopen its stream on another with the
//! reference re-established when that replica dies, and new sessions must be counted per
//! replica. So fusion keeps one lazily connected channel per replica and picks for each new
//! stream the available replica with the fewest active sessions, ties in turn (round robin).
//!
//! A replica is *available* while it is listed (in the last resolution), its last health check
//! (`--downstream-health-ms`) did not say otherwise, and no stream failed on it since (a failure
//! marks it until a health check answers SERVING again, or for [`FAILED_RETRY`] when health
//! checks are off). When no replica is available, the listed ones are tried anyway (the marks
//! may be stale), so a service that comes back is used by the next session.
//!
//! Client TLS (fusion's identity for mutual TLS, hot-reloaded) applies to every replica: each
//! channel is built from the identity in force when it was built, and rebuilt for new streams
//! once the identity changes. A replica found through DNS is verified against the DNS name, not
//! its pod address (the certificate must carry the Service's name).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::{Duration, Instant};

use capsule_service::metrics::{Counter, Gauge, Registry};
use capsule_service::reload::Reloadable;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

/// How long a replica a stream failed on is avoided when no health checks clear it sooner.
pub const FAILED_RETRY: Duration = Duration::from_secs(5);
/// Default interval between resolutions of `dns:///` targets, milliseconds.
pub const DEFAULT_RESOLVE_MS: u64 = 5_000;
/// Longest wait for one resolution.
const RESOLVE_TIMEOUT: Duration = Duration::from_secs(5);

/// One target of a downstream address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// A fixed URL (one replica).
    Url(String),
    /// A DNS name whose addresses are the replicas, on `port`.
    Dns { host: String, port: u16 },
}

/// The targets of a downstream address: a comma-separated list of URLs and `dns:///HOST:PORT`
/// names. Errors are sentences naming the bad part.
pub fn parse_targets(spec: &str) -> Result<Vec<Target>, String> {
    let mut targets = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some(rest) = part.strip_prefix("dns:") {
            // dns:///host:port (no authority) or dns:host:port, as gRPC names them.
            let name = match rest.strip_prefix("//") {
                Some(r) => r
                    .strip_prefix('/')
                    .ok_or_else(|| format!("{part:?}: a DNS authority is not supported; write dns:///HOST:PORT"))?,
                None => rest,
            };
            let (host, port) =
                name.rsplit_once(':').ok_or_else(|| format!("{part:?}: dns:///HOST:PORT needs a port"))?;
            let host = host.trim_start_matches('[').trim_end_matches(']');
            let port: u16 = port.parse().map_err(|_| format!("{part:?}: {port:?} is not a port number"))?;
            if host.is_empty() || port == 0 {
                return Err(format!("{part:?}: dns:///HOST:PORT needs a host name and a port above 0"));
            }
            targets.push(Target::Dns { host: host.to_string(), port });
        } else {
            if !part.contains("://") || Endpoint::from_shared(part.to_string()).is_err() {
                return Err(format!("{part:?} is neither a URL such as http://127.0.0.1:50052 nor dns:///HOST:PORT"));
            }
            targets.push(Target::Url(part.to_string()));
        }
    }
    if targets.is_empty() {
        return Err("no address given (a URL such as http://127.0.0.1:50052, or dns:///HOST:PORT)".into());
    }
    Ok(targets)
}

/// Fusion's client TLS identity in force (`None`: plaintext), swapped whole on a reload.
#[derive(Debug, Clone, Default)]
pub struct Identity {
    pub tls: Option<ClientTlsConfig>,
}

/// Channel settings common to every replica.
#[derive(Debug, Clone, Copy)]
pub struct ChannelSettings {
    pub connect_timeout: Duration,
    pub keepalive: Duration,
}

/// `e` and its sources ("TLS: transport error: the certificate and key do not match").
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// A channel to `url`, lazily connected; with TLS verified against `domain` when given.
pub fn channel(
    url: &str,
    domain: Option<&str>,
    settings: ChannelSettings,
    tls: Option<&ClientTlsConfig>,
) -> Result<Channel, String> {
    let mut endpoint = Endpoint::from_shared(url.to_string()).map_err(|e| format!("{url}: {e}"))?;
    if let Some(tls) = tls {
        if !url.starts_with("https://") {
            return Err(format!(
                "{url}: TLS towards the downstream services (--downstream-ca/-cert) needs an https:// URL"
            ));
        }
        let tls = match domain {
            Some(d) => tls.clone().domain_name(d),
            None => tls.clone(),
        };
        // Builds the rustls configuration now: a certificate and a key that do not match are
        // refused here, before any connection.
        endpoint = endpoint.tls_config(tls).map_err(|e| format!("{url}: TLS: {}", error_chain(&e)))?;
    }
    let keepalive = settings.keepalive.max(Duration::from_millis(1));
    Ok(endpoint
        .connect_timeout(settings.connect_timeout.max(Duration::from_millis(1)))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(keepalive)
        .keep_alive_timeout(keepalive)
        .keep_alive_while_idle(true)
        .connect_lazy())
}

/// One replica of a downstream service.
#[derive(Debug)]
pub struct Replica {
    /// Its URL (`http://10.0.0.5:50052`): its name in logs, messages and metrics.
    pub url: String,
    /// The name its certificate must carry (DNS targets), else the URL's host.
    domain: Option<String>,
    /// Sessions with a stream open on it now.
    active: AtomicUsize,
    sessions: Gauge,
    /// 1 while new sessions may use it (health and failures), else 0.
    up: Gauge,
    /// The last health check's verdict (true until one says otherwise).
    healthy: AtomicBool,
    /// When a stream last failed on it (cleared by a SERVING health check).
    failed_at: Mutex<Option<Instant>>,
    /// Whether the last resolution still listed it.
    listed: AtomicBool,
    /// The channel, and the identity it was built with.
    channel: Mutex<Option<(Arc<Identity>, Channel)>>,
}

impl Replica {
    /// Sessions with a stream on it now.
    pub fn active(&self) -> usize {
        self.active.load(Ordering::Relaxed)
    }

    fn available(&self) -> bool {
        let failed = *self.failed_at.lock().unwrap_or_else(PoisonError::into_inner);
        self.listed.load(Ordering::Relaxed)
            && self.healthy.load(Ordering::Relaxed)
            && failed.is_none_or(|t| t.elapsed() >= FAILED_RETRY)
    }

    /// A stream failed on it: new streams avoid it until a health check says SERVING (or
    /// [`FAILED_RETRY`] passes).
    pub fn mark_failed(&self) {
        *self.failed_at.lock().unwrap_or_else(PoisonError::into_inner) = Some(Instant::now());
        self.up.set(0);
    }

    /// Records a health check's verdict; SERVING also clears a failure mark.
    pub fn set_healthy(&self, serving: bool) {
        self.healthy.store(serving, Ordering::Relaxed);
        if serving {
            *self.failed_at.lock().unwrap_or_else(PoisonError::into_inner) = None;
        }
        self.up.set(i64::from(serving));
    }

    /// Whether the last health check said SERVING.
    pub fn is_healthy(&self) -> bool {
        self.healthy.load(Ordering::Relaxed)
    }

    /// The channel for the identity in force (rebuilt when it changed).
    pub fn channel(&self, identity: &Arc<Identity>, settings: ChannelSettings) -> Result<Channel, String> {
        let mut slot = self.channel.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some((built_with, channel)) = slot.as_ref()
            && Arc::ptr_eq(built_with, identity)
        {
            return Ok(channel.clone());
        }
        let channel = channel(&self.url, self.domain.as_deref(), settings, identity.tls.as_ref())?;
        *slot = Some((identity.clone(), channel.clone()));
        Ok(channel)
    }
}

/// A session's use of a replica: counted in its active sessions until dropped.
#[derive(Debug)]
pub struct Lease {
    pub replica: Arc<Replica>,
    /// The replica's channel (kept by the stream to its end, whatever reloads follow).
    pub channel: Channel,
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.replica.active.fetch_sub(1, Ordering::Relaxed);
        self.replica.sessions.add(-1);
    }
}

/// The replicas of one downstream service.
#[derive(Debug)]
pub struct Pool {
    /// Metric label: `preprocess` or `magloc`.
    pub service: &'static str,
    /// "the preprocessing service", for messages.
    pub what: &'static str,
    /// The address as configured, for messages.
    pub spec: String,
    targets: Vec<Target>,
    replicas: RwLock<Vec<Arc<Replica>>>,
    /// Serialises picks (so concurrent new sessions see each other's counts) and turns the
    /// round robin.
    pick: Mutex<usize>,
    identity: Reloadable<Identity>,
    settings: ChannelSettings,
    registry: Registry,
    /// Streams reopened on another replica after theirs failed.
    pub failovers: Counter,
    /// Failovers that found no replica left (the session ended UNAVAILABLE).
    pub failovers_failed: Counter,
}

const SESSIONS_NAME: &str = "downstream_sessions";
const SESSIONS_HELP: &str = "Sessions with a stream open on each downstream replica.";
const UP_NAME: &str = "downstream_replica_up";
const UP_HELP: &str =
    "1 while new sessions may use a downstream replica (its health check passes, no stream failed on it since).";

impl Pool {
    /// The pool of `spec`'s targets (URLs listed now, DNS names at the first [`Pool::resolve`]).
    pub fn new(
        service: &'static str,
        what: &'static str,
        spec: &str,
        identity: Reloadable<Identity>,
        settings: ChannelSettings,
        registry: &Registry,
    ) -> Result<Self, String> {
        let targets = parse_targets(spec)?;
        let tls = identity.get().tls.is_some();
        for t in &targets {
            if let Target::Url(url) = t
                && tls
                && !url.starts_with("https://")
            {
                return Err(format!(
                    "{url}: TLS towards the downstream services (--downstream-ca/-cert) needs an https:// URL"
                ));
            }
        }
        let labels = [("service", service)];
        let pool = Self {
            service,
            what,
            spec: spec.to_string(),
            targets,
            replicas: RwLock::new(Vec::new()),
            pick: Mutex::new(0),
            identity,
            settings,
            registry: registry.clone(),
            failovers: registry.counter_with_labels(
                "downstream_failovers_total",
                "Session streams reopened on another downstream replica after theirs failed.",
                &labels,
            ),
            failovers_failed: registry.counter_with_labels(
                "downstream_failovers_failed_total",
                "Session streams whose downstream replica failed with no other replica to go to.",
                &labels,
            ),
        };
        let fixed: Vec<(String, Option<String>)> = pool
            .targets
            .iter()
            .filter_map(|t| match t {
                Target::Url(u) => Some((u.clone(), None)),
                Target::Dns { .. } => None,
            })
            .collect();
        pool.replace(fixed);
        Ok(pool)
    }

    /// Whether some target is a DNS name (so [`Pool::resolve`] has work).
    pub fn resolves(&self) -> bool {
        self.targets.iter().any(|t| matches!(t, Target::Dns { .. }))
    }

    /// The replicas known now.
    pub fn replicas(&self) -> Vec<Arc<Replica>> {
        self.replicas.read().unwrap_or_else(PoisonError::into_inner).clone()
    }

    fn replica(&self, url: String, domain: Option<String>) -> Arc<Replica> {
        let labels = [("service", self.service), ("endpoint", url.as_str())];
        let sessions = self.registry.gauge_with_labels(SESSIONS_NAME, SESSIONS_HELP, &labels);
        let up = self.registry.gauge_with_labels(UP_NAME, UP_HELP, &labels);
        up.set(1);
        Arc::new(Replica {
            url,
            domain,
            active: AtomicUsize::new(0),
            sessions,
            up,
            healthy: AtomicBool::new(true),
            failed_at: Mutex::new(None),
            listed: AtomicBool::new(true),
            channel: Mutex::new(None),
        })
    }

    /// Makes `listed` the replicas: known ones keep their state, new ones are added, the others
    /// are dropped (the sessions on them keep their channel until their stream ends or fails).
    fn replace(&self, listed: Vec<(String, Option<String>)>) {
        let mut replicas = self.replicas.write().unwrap_or_else(PoisonError::into_inner);
        let mut next = Vec::with_capacity(listed.len());
        for (url, domain) in listed {
            if next.iter().any(|r: &Arc<Replica>| r.url == url) {
                continue;
            }
            match replicas.iter().find(|r| r.url == url) {
                Some(r) => next.push(r.clone()),
                None => {
                    tracing::info!(service = self.service, endpoint = %url, "downstream replica added");
                    next.push(self.replica(url, domain));
                }
            }
        }
        for gone in replicas.iter().filter(|r| !next.iter().any(|n| n.url == r.url)) {
            gone.listed.store(false, Ordering::Relaxed);
            gone.up.set(0);
            tracing::info!(service = self.service, endpoint = %gone.url, "downstream replica no longer listed");
        }
        *replicas = next;
    }

    /// Resolves the DNS targets again and updates the replicas. A name that does not resolve
    /// keeps its previous replicas (logged): a DNS hiccup must not empty the pool.
    pub async fn resolve(&self) {
        if !self.resolves() {
            return;
        }
        let scheme = if self.identity.get().tls.is_some() { "https" } else { "http" };
        let known = self.replicas();
        let mut listed = Vec::new();
        for t in &self.targets {
            match t {
                Target::Url(u) => listed.push((u.clone(), None)),
                Target::Dns { host, port } => {
                    let found = tokio::time::timeout(RESOLVE_TIMEOUT, tokio::net::lookup_host((host.as_str(), *port)))
                        .await
                        .map_err(|_| format!("no answer within {} s", RESOLVE_TIMEOUT.as_secs()))
                        .and_then(|r| r.map_err(|e| e.to_string()))
                        .map(|addrs| addrs.collect::<Vec<SocketAddr>>());
                    match found {
                        Ok(addrs) if !addrs.is_empty() => {
                            let mut addrs = addrs;
                            addrs.sort();
                            addrs.dedup();
                            listed.extend(addrs.into_iter().map(|a| (format!("{scheme}://{a}"), Some(host.clone()))));
                        }
                        outcome => {
                            let why = outcome.err().unwrap_or_else(|| "no address".into());
                            tracing::warn!(service = self.service, %host, error = %why, "cannot resolve a downstream name: its replicas stay as they were");
                            listed.extend(
                                known
                                    .iter()
                                    .filter(|r| r.domain.as_deref() == Some(host.as_str()))
                                    .map(|r| (r.url.clone(), r.domain.clone())),
                            );
                        }
                    }
                }
            }
        }
        self.replace(listed);
    }

    /// Leases the replica for a new stream, skipping `tried` (URLs): the available one with the
    /// fewest active sessions, ties in turn; when none is available, the listed one with the
    /// fewest (a last try). `Err` says why there is none.
    pub fn lease(&self, tried: &[String]) -> Result<Lease, String> {
        let replicas = self.replicas();
        if replicas.is_empty() {
            return Err(format!("no replica of {} is known ({} resolved to no address yet)", self.what, self.spec));
        }
        let candidates: Vec<&Arc<Replica>> = replicas.iter().filter(|r| !tried.contains(&r.url)).collect();
        if candidates.is_empty() {
            return Err(format!("no other replica of {} is left ({})", self.what, tried.join(", ")));
        }
        let mut turn = self.pick.lock().unwrap_or_else(PoisonError::into_inner);
        let available: Vec<&Arc<Replica>> = candidates.iter().copied().filter(|r| r.available()).collect();
        let from = if available.is_empty() { &candidates } else { &available };
        let start = *turn % from.len();
        let mut best = from[start];
        for i in 1..from.len() {
            let r = from[(start + i) % from.len()];
            if r.active() < best.active() {
                best = r;
            }
        }
        *turn = turn.wrapping_add(1);
        let channel = best.channel(&self.identity.get(), self.settings)?;
        best.active.fetch_add(1, Ordering::Relaxed);
        best.sessions.add(1);
        Ok(Lease { replica: best.clone(), channel })
    }

    /// The channel of `replica` for a health check (built with the identity in force).
    pub fn channel_of(&self, replica: &Replica) -> Result<Channel, String> {
        replica.channel(&self.identity.get(), self.settings)
    }
}

/// Resolves `pools` every `interval` until `stop` resolves (nothing to do without DNS targets).
pub async fn resolve_every(pools: Vec<Arc<Pool>>, interval: Duration, stop: capsule_service::Shutdown) {
    let pools: Vec<_> = pools.into_iter().filter(|p| p.resolves()).collect();
    if pools.is_empty() || interval.is_zero() {
        return;
    }
    loop {
        tokio::select! {
            () = stop.wait() => return,
            () = tokio::time::sleep(interval) => {}
        }
        for p in &pools {
            p.resolve().await;
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn settings() -> ChannelSettings {
        ChannelSettings { connect_timeout: Duration::from_secs(1), keepalive: Duration::from_secs(1) }
    }

    fn pool(spec: &str) -> Pool {
        Pool::new(
            "preprocess",
            "the preprocessing service",
            spec,
            Reloadable::fixed(Identity::default()),
            settings(),
            &Registry::new("t"),
        )
        .unwrap()
    }

    #[test]
    fn targets_parse_and_bad_ones_are_named() {
        assert_eq!(
            parse_targets(" http://127.0.0.1:1 , dns:///pre.ns.svc:50052,dns:[::1]:7").unwrap(),
            vec![
                Target::Url("http://127.0.0.1:1".into()),
                Target::Dns { host: "pre.ns.svc".into(), port: 50052 },
                Target::Dns { host: "::1".into(), port: 7 },
            ]
        );
        for (bad, says) in [
            ("", "no address"),
            ("localhost:1", "neither a URL"),
            ("dns:///pre.ns.svc", "needs a port"),
            ("dns:///pre:http", "not a port"),
            ("dns://8.8.8.8/pre:1", "authority"),
            ("dns:///:5", "host name"),
        ] {
            let e = parse_targets(bad).unwrap_err();
            assert!(e.contains(says), "{bad:?}: {e}");
        }
    }

    /// New sessions go to the replica with the fewest, ties in turn; a failed replica is
    /// avoided until a health check clears it; with none available the listed ones are tried.
    #[tokio::test]
    async fn leases_spread_by_active_sessions_and_avoid_failed_replicas() {
        let p = pool("http://127.0.0.1:1,http://127.0.0.1:2");
        let leases: Vec<Lease> = (0..10).map(|_| p.lease(&[]).unwrap()).collect();
        let on = |port: &str| leases.iter().filter(|l| l.replica.url.ends_with(port)).count();
        assert_eq!((on(":1"), on(":2")), (5, 5));
        // Ending two sessions on :1 sends the next two there.
        let mut leases: Vec<Lease> = leases.into_iter().collect();
        let pos = leases.iter().position(|l| l.replica.url.ends_with(":1")).unwrap();
        leases.remove(pos);
        let pos = leases.iter().position(|l| l.replica.url.ends_with(":1")).unwrap();
        leases.remove(pos);
        assert!(p.lease(&[]).unwrap().replica.url.ends_with(":1"));
        // A failure on :2 sends everything to :1 until a health check says SERVING.
        let two = p.replicas().into_iter().find(|r| r.url.ends_with(":2")).unwrap();
        two.mark_failed();
        for _ in 0..4 {
            let l = p.lease(&[]).unwrap();
            assert!(l.replica.url.ends_with(":1"));
            leases.push(l);
        }
        two.set_healthy(true);
        assert!(p.lease(&[]).unwrap().replica.url.ends_with(":2"));
        // Excluding the one tried; none left; all failed still gives a last try.
        assert!(p.lease(&["http://127.0.0.1:1".into()]).unwrap().replica.url.ends_with(":2"));
        let all = ["http://127.0.0.1:1".to_string(), "http://127.0.0.1:2".to_string()];
        assert!(p.lease(&all).unwrap_err().contains("no other replica"));
        for r in p.replicas() {
            r.set_healthy(false);
        }
        assert!(p.lease(&[]).is_ok());
        drop(leases);
        assert!(p.replicas().iter().all(|r| r.active() == 0));
    }

    #[tokio::test]
    async fn dns_names_resolve_to_replicas_verified_against_the_name() {
        let p = pool("dns:///localhost:50999");
        assert!(p.replicas().is_empty());
        assert!(p.lease(&[]).unwrap_err().contains("resolved to no address"));
        p.resolve().await;
        let replicas = p.replicas();
        assert!(replicas.iter().any(|r| r.url == "http://127.0.0.1:50999"), "{replicas:?}");
        assert!(replicas.iter().all(|r| r.domain.as_deref() == Some("localhost")));
        // A name that stops resolving keeps the replicas it had.
        let q = pool("dns:///no-such-host.invalid:1");
        q.resolve().await;
        assert!(q.replicas().is_empty());
    }
}
