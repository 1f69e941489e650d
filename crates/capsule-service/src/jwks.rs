//! The identity provider's JSON Web Key Set (RFC 7517) fetched over HTTP(S)
//! (`--auth-jwks-url`): the keys JWTs are verified against ([`crate::jwt`]), selected by the
//! token's `kid`.
//!
//! - Only `https://` URLs, or `http://` to a loopback address (a sidecar, a test), unless
//!   `--insecure`: the key set decides who may call, so it must not be readable or alterable on
//!   the wire. HTTPS trusts `--auth-jwks-ca` (PEM) or, without it, the system's CA bundle
//!   (`SSL_CERT_FILE` or the usual distribution paths).
//! - The first fetch happens at start and must succeed (a server that could verify no token is
//!   refused with the reason). After that the set is fetched again every `--reload-interval-ms`;
//!   a fetch that fails or returns something that is not a usable key set (an HTTP error, junk,
//!   more than [`MAX_JWKS_BYTES`], no signing key) is logged and the last good set stays in
//!   force.
//! - A token whose `kid` is not in the set is refused, and asks for an early fetch (the
//!   provider may just have rotated): at most one per `--auth-jwks-min-refetch-ms`, however many
//!   such tokens arrive, so strangers cannot make the server hammer the provider.
//! - Keys taken: `RSA` (`n`, `e`; 2048 to 8192 bits: RS256/384/512, PS256/384/512), `EC` P-256
//!   (ES256) and P-384 (ES384) (`x`, `y`), `OKP` Ed25519 (EdDSA) (`x`); a key's `alg`, when
//!   given, narrows it to that algorithm. Skipped (the rest of the set still counts): keys for
//!   encryption (`use` other than `sig`), symmetric `oct` keys (never: an HMAC secret in a
//!   public set would let anyone sign), other key types and curves. Redirects are not followed.

use std::fmt;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::Duration;

use base64::Engine as _;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use jsonwebtoken::{Algorithm, DecodingKey};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::jwt::Key;

/// Largest key set accepted, bytes (a provider's set is a few KB).
pub const MAX_JWKS_BYTES: usize = 1 << 20;
/// Most keys taken from one set (each token may be tried against every key without a `kid`).
pub const MAX_JWKS_KEYS: usize = 64;
/// Time one fetch (connect, TLS, request, body) may take.
pub const JWKS_FETCH_TIMEOUT: Duration = Duration::from_secs(10);
/// Default shortest time between two fetches asked for by tokens with an unknown `kid`,
/// milliseconds.
pub const DEFAULT_JWKS_MIN_REFETCH_MS: u64 = 5_000;
/// Longest `kid` taken from a set or shown in a message.
const MAX_KID_LEN: usize = 256;

/// Where the key set comes from and how it is kept fresh.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JwksConfig {
    /// `https://...` (or `http://` to loopback, or anywhere with `insecure`).
    pub url: String,
    /// CA certificate(s) (PEM) the provider's HTTPS certificate must chain to; `None`: the
    /// system's bundle.
    pub ca: Option<PathBuf>,
    /// Interval of the regular fetches; `None`: only at start and for unknown `kid`s.
    pub refresh: Option<Duration>,
    /// Shortest time between two fetches asked for by unknown `kid`s.
    pub min_refetch: Duration,
    /// Allow plain `http://` to a host other than loopback.
    pub insecure: bool,
    /// Time one fetch may take.
    pub timeout: Duration,
    /// Largest response body accepted, bytes.
    pub max_bytes: usize,
}

impl JwksConfig {
    /// `url` with the default bounds, refreshed every `refresh`.
    pub fn new(url: impl Into<String>, refresh: Option<Duration>) -> Self {
        Self {
            url: url.into(),
            ca: None,
            refresh,
            min_refetch: Duration::from_millis(DEFAULT_JWKS_MIN_REFETCH_MS),
            insecure: false,
            timeout: JWKS_FETCH_TIMEOUT,
            max_bytes: MAX_JWKS_BYTES,
        }
    }
}

/// Why the key set could not be had.
#[derive(Debug, thiserror::Error)]
pub enum JwksError {
    #[error("the JWKS URL {url:?} {reason}")]
    Url { url: String, reason: String },
    #[error(
        "refusing to fetch the JWKS from {url} over plain http: the key set decides who may call, and \
         {host} is not a loopback address. Use https:// (the provider's TLS), or pass --insecure"
    )]
    Plaintext { url: String, host: String },
    #[error("the CA bundle for the JWKS URL: {0}")]
    Ca(String),
    #[error("cannot reach {url}: {reason}")]
    Connect { url: String, reason: String },
    #[error("{url} did not answer within {} ms", timeout.as_millis())]
    Timeout { url: String, timeout: Duration },
    #[error("{url} answered HTTP {status}{hint}")]
    Status { url: String, status: u16, hint: &'static str },
    #[error("{url} answered more than {max} bytes: not a key set (the limit is {max} bytes)")]
    TooLarge { url: String, max: usize },
    #[error("{url} did not answer a JSON Web Key Set ({reason})")]
    NotAKeySet { url: String, reason: String },
    #[error("{url} lists no usable signing key{skipped}")]
    NoUsableKey { url: String, skipped: String },
}

/// The parts of a JWKS URL a fetch needs.
#[derive(Debug, Clone, PartialEq, Eq)]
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

fn parse_url(url: &str, insecure: bool) -> Result<Target, JwksError> {
    let bad = |reason: &str| JwksError::Url { url: url.to_string(), reason: reason.to_string() };
    let uri: hyper::Uri = url.parse().map_err(|e| bad(&format!("is not a URL ({e})")))?;
    let https = match uri.scheme_str() {
        Some("https") => true,
        Some("http") => false,
        _ => return Err(bad("must start with https:// (or http:// to a loopback address)")),
    };
    let authority = uri.authority().ok_or_else(|| bad("names no host"))?;
    if authority.as_str().contains('@') {
        return Err(bad("carries credentials (user@host): a key set is public, give the bare URL"));
    }
    let host = authority.host().to_string();
    if host.is_empty() {
        return Err(bad("names no host"));
    }
    if !https && !insecure && !is_loopback_host(&host) {
        return Err(JwksError::Plaintext { url: url.to_string(), host });
    }
    let port = authority.port_u16().unwrap_or(if https { 443 } else { 80 });
    let path = uri.path_and_query().map_or("/", |p| p.as_str()).to_string();
    Ok(Target { https, host, port, authority: authority.as_str().to_string(), path })
}

/// System CA bundles, the first present is used (Debian/Ubuntu/Alpine, Fedora/RHEL, others).
const SYSTEM_CA_BUNDLES: [&str; 4] = [
    "/etc/ssl/certs/ca-certificates.crt",
    "/etc/pki/tls/certs/ca-bundle.crt",
    "/etc/ssl/cert.pem",
    "/etc/ssl/ca-bundle.pem",
];

fn tls_config(ca: Option<&std::path::Path>) -> Result<rustls::ClientConfig, JwksError> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject as _;
    let path = match ca {
        Some(p) => p.to_path_buf(),
        None => std::env::var_os("SSL_CERT_FILE")
            .map(PathBuf::from)
            .or_else(|| SYSTEM_CA_BUNDLES.iter().map(PathBuf::from).find(|p| p.exists()))
            .ok_or_else(|| {
                JwksError::Ca(
                    "no system CA bundle found (SSL_CERT_FILE, /etc/ssl/certs/ca-certificates.crt, ...): give the \
                     CA of the identity provider's certificate with --auth-jwks-ca"
                        .into(),
                )
            })?,
    };
    let pem = std::fs::read(&path).map_err(|e| JwksError::Ca(format!("cannot read {}: {e}", path.display())))?;
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_slice_iter(&pem) {
        let cert = cert.map_err(|e| JwksError::Ca(format!("{}: {e}", path.display())))?;
        // A system bundle may hold a certificate rustls cannot use; the others still count.
        let _ = roots.add(cert);
    }
    if roots.is_empty() {
        return Err(JwksError::Ca(format!("{} holds no usable CA certificate (PEM)", path.display())));
    }
    // ring, as everywhere in this crate (see tls.rs).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| JwksError::Ca(e.to_string()))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(config)
}

/// Fetches and parses key sets from one URL.
struct Fetcher {
    url: String,
    target: Target,
    tls: Option<tokio_rustls::TlsConnector>,
    insecure: bool,
    timeout: Duration,
    max_bytes: usize,
}

trait Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Send + Unpin {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Send + Unpin> Io for T {}

impl Fetcher {
    fn new(config: &JwksConfig) -> Result<Self, JwksError> {
        let target = parse_url(&config.url, config.insecure)?;
        let tls = if target.https {
            Some(tokio_rustls::TlsConnector::from(Arc::new(tls_config(config.ca.as_deref())?)))
        } else {
            None
        };
        Ok(Self {
            url: config.url.clone(),
            target,
            tls,
            insecure: config.insecure,
            timeout: config.timeout,
            max_bytes: config.max_bytes,
        })
    }

    fn connect_error(&self, reason: impl fmt::Display) -> JwksError {
        JwksError::Connect { url: self.url.clone(), reason: reason.to_string() }
    }

    async fn connect(&self) -> Result<Box<dyn Io>, JwksError> {
        let t = &self.target;
        let host = t.host.trim_start_matches('[').trim_end_matches(']');
        let addrs: Vec<SocketAddr> =
            tokio::net::lookup_host((host, t.port)).await.map_err(|e| self.connect_error(e))?.collect();
        // `localhost` must really be loopback for plain http.
        let addrs: Vec<SocketAddr> =
            addrs.into_iter().filter(|a| t.https || self.insecure || a.ip().is_loopback()).collect();
        let mut last = self.connect_error(format!("{host} resolves to no address this fetch may use"));
        for addr in addrs {
            match tokio::net::TcpStream::connect(addr).await {
                Ok(tcp) => {
                    let _ = tcp.set_nodelay(true);
                    let Some(tls) = &self.tls else { return Ok(Box::new(tcp)) };
                    let name = rustls::pki_types::ServerName::try_from(host.to_string())
                        .map_err(|e| self.connect_error(format!("{host}: {e}")))?;
                    return match tls.connect(name, tcp).await {
                        Ok(s) => Ok(Box::new(s)),
                        Err(e) => Err(self.connect_error(format!("TLS: {e}"))),
                    };
                }
                Err(e) => last = self.connect_error(format!("{addr}: {e}")),
            }
        }
        Err(last)
    }

    async fn get(&self) -> Result<Vec<u8>, JwksError> {
        use http_body_util::BodyExt as _;
        let io = self.connect().await?;
        let (mut sender, connection) = hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(io))
            .await
            .map_err(|e| self.connect_error(e))?;
        // The connection ends when the request and its body are dropped; bounded anyway.
        let timeout = self.timeout;
        tokio::spawn(async move {
            let _ = tokio::time::timeout(timeout, connection).await;
        });
        let request = hyper::Request::get(self.target.path.as_str())
            .header(hyper::header::HOST, self.target.authority.as_str())
            .header(hyper::header::ACCEPT, "application/jwk-set+json, application/json")
            .header(hyper::header::USER_AGENT, concat!("capsule-service/", env!("CARGO_PKG_VERSION")))
            .body(http_body_util::Empty::<hyper::body::Bytes>::new())
            .map_err(|e| self.connect_error(e))?;
        let response = sender.send_request(request).await.map_err(|e| self.connect_error(e))?;
        let status = response.status();
        if status != hyper::StatusCode::OK {
            let hint = if status.is_redirection() {
                ": redirects are not followed, give the final URL (the `jwks_uri` of the provider's \
                 .well-known/openid-configuration)"
            } else {
                ""
            };
            return Err(JwksError::Status { url: self.url.clone(), status: status.as_u16(), hint });
        }
        let too_large = || JwksError::TooLarge { url: self.url.clone(), max: self.max_bytes };
        let declared = response
            .headers()
            .get(hyper::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<u64>().ok());
        if declared.is_some_and(|n| n > self.max_bytes as u64) {
            return Err(too_large());
        }
        let body = http_body_util::Limited::new(response.into_body(), self.max_bytes).collect().await.map_err(|e| {
            if e.downcast_ref::<http_body_util::LengthLimitError>().is_some() {
                too_large()
            } else {
                self.connect_error(format!("reading the answer: {e}"))
            }
        })?;
        Ok(body.to_bytes().to_vec())
    }

    /// One fetch: the usable keys and the body's hash (to log only changes).
    async fn fetch(&self) -> Result<(Vec<Key>, [u8; 32]), JwksError> {
        let body = tokio::time::timeout(self.timeout, self.get())
            .await
            .map_err(|_| JwksError::Timeout { url: self.url.clone(), timeout: self.timeout })??;
        let keys = parse_set(&body).map_err(|e| match e {
            SetError::NotASet(reason) => JwksError::NotAKeySet { url: self.url.clone(), reason },
            SetError::NoUsableKey(skipped) => JwksError::NoUsableKey { url: self.url.clone(), skipped },
        })?;
        Ok((keys, Sha256::digest(&body).into()))
    }
}

#[derive(Debug, PartialEq, Eq)]
enum SetError {
    NotASet(String),
    NoUsableKey(String),
}

#[derive(Deserialize)]
struct RawSet {
    keys: Vec<serde_json::Value>,
}

#[derive(Deserialize)]
struct RawKey {
    kty: String,
    kid: Option<String>,
    #[serde(rename = "use")]
    use_: Option<String>,
    alg: Option<String>,
    crv: Option<String>,
    n: Option<String>,
    e: Option<String>,
    x: Option<String>,
    y: Option<String>,
}

fn b64(field: &Option<String>, name: &str) -> Result<Vec<u8>, String> {
    let text = field.as_deref().ok_or_else(|| format!("lacks `{name}`"))?;
    URL_SAFE_NO_PAD.decode(text.trim_end_matches('=')).map_err(|_| format!("`{name}` is not base64url"))
}

fn narrowed(allowed: &[Algorithm], alg: Option<&str>) -> Result<Vec<Algorithm>, String> {
    let Some(alg) = alg else { return Ok(allowed.to_vec()) };
    let named: Algorithm = alg.parse().map_err(|_| format!("unknown `alg` {alg:?}"))?;
    if allowed.contains(&named) { Ok(vec![named]) } else { Err(format!("`alg` {alg:?} does not fit the key type")) }
}

/// One JWK as a verification key, or why it is skipped.
fn key_of_jwk(raw: &RawKey) -> Result<Key, String> {
    use Algorithm::*;
    if raw.use_.as_deref().is_some_and(|u| u != "sig") {
        return Err("is for encryption (`use` is not `sig`)".into());
    }
    let kid = raw.kid.clone();
    if kid.as_ref().is_some_and(|k| k.len() > MAX_KID_LEN) {
        return Err(format!("`kid` is longer than {MAX_KID_LEN} characters"));
    }
    let alg = raw.alg.as_deref();
    match (raw.kty.as_str(), raw.crv.as_deref()) {
        ("RSA", _) => {
            let n = b64(&raw.n, "n")?;
            let e = b64(&raw.e, "e")?;
            let bits = n.iter().skip_while(|b| **b == 0).count() * 8;
            if !(2048..=8192).contains(&bits) {
                return Err(format!("RSA modulus of about {bits} bits (2048 to 8192 are taken)"));
            }
            if e.is_empty() || e.len() > 8 {
                return Err("RSA exponent `e` out of range".into());
            }
            let algorithms = narrowed(&[RS256, RS384, RS512, PS256, PS384, PS512], alg)?;
            Ok(Key { key: DecodingKey::from_rsa_raw_components(&n, &e), algorithms, kind: "rsa", kid })
        }
        ("EC", Some(crv @ ("P-256" | "P-384"))) => {
            let (len, algorithm, kind) = if crv == "P-256" { (32, ES256, "ec-p256") } else { (48, ES384, "ec-p384") };
            let x = b64(&raw.x, "x")?;
            let y = b64(&raw.y, "y")?;
            if x.len() != len || y.len() != len {
                return Err(format!("{crv} coordinates must be {len} bytes each"));
            }
            let mut point = Vec::with_capacity(1 + 2 * len);
            point.push(0x04);
            point.extend_from_slice(&x);
            point.extend_from_slice(&y);
            Ok(Key { key: DecodingKey::from_ec_der(&point), algorithms: narrowed(&[algorithm], alg)?, kind, kid })
        }
        ("OKP", Some("Ed25519")) => {
            let x = b64(&raw.x, "x")?;
            if x.len() != 32 {
                return Err("an Ed25519 key `x` must be 32 bytes".into());
            }
            Ok(Key { key: DecodingKey::from_ed_der(&x), algorithms: narrowed(&[EdDSA], alg)?, kind: "ed25519", kid })
        }
        ("oct", _) => Err("is a symmetric (HMAC) key, never accepted from a key set".into()),
        ("EC" | "OKP", crv) => {
            Err(format!("curve {:?} is not supported (P-256, P-384, Ed25519 are)", crv.unwrap_or("")))
        }
        (kty, _) => Err(format!("key type {kty:?} is not supported (RSA, EC, OKP are)")),
    }
}

/// The shown form of a `kid` from outside (bounded, escaped).
pub(crate) fn shown_kid(kid: &str) -> String {
    let cut: String = kid.chars().take(64).collect();
    if cut.len() < kid.len() { format!("{cut:?}...") } else { format!("{cut:?}") }
}

/// The usable keys of a JWKS document.
fn parse_set(body: &[u8]) -> Result<Vec<Key>, SetError> {
    let set: RawSet = serde_json::from_slice(body).map_err(|e| SetError::NotASet(format!("{e}")))?;
    if set.keys.len() > MAX_JWKS_KEYS {
        return Err(SetError::NotASet(format!("{} keys; at most {MAX_JWKS_KEYS} are taken", set.keys.len())));
    }
    let mut keys = Vec::new();
    let mut skipped = Vec::new();
    for (i, value) in set.keys.into_iter().enumerate() {
        let outcome =
            serde_json::from_value::<RawKey>(value).map_err(|e| format!("is not a JWK ({e})")).and_then(|raw| {
                key_of_jwk(&raw).map_err(|e| match &raw.kid {
                    Some(k) => format!("kid {}: {e}", shown_kid(k)),
                    None => e,
                })
            });
        match outcome {
            Ok(key) => keys.push(key),
            Err(why) => skipped.push(format!("key {}: {why}", i + 1)),
        }
    }
    if keys.is_empty() {
        let skipped = if skipped.is_empty() { String::new() } else { format!(" ({})", skipped.join("; ")) };
        return Err(SetError::NoUsableKey(skipped));
    }
    if !skipped.is_empty() {
        tracing::debug!(skipped = %skipped.join("; "), "JWKS keys skipped");
    }
    Ok(keys)
}

struct Shared {
    url: String,
    min_refetch: Duration,
    current: RwLock<Arc<Vec<Key>>>,
    wake: tokio::sync::Notify,
}

/// The identity provider's keys in force, kept fresh by a background task. Cheap to clone.
#[derive(Clone)]
pub struct JwksKeys {
    shared: Arc<Shared>,
}

impl fmt::Debug for JwksKeys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let keys = self.keys();
        f.debug_struct("JwksKeys")
            .field("url", &self.shared.url)
            .field("keys", &keys.iter().map(|k| (k.kind, k.kid.as_deref().unwrap_or(""))).collect::<Vec<_>>())
            .finish()
    }
}

fn kids(keys: &[Key]) -> String {
    let mut names: Vec<String> = keys.iter().take(8).map(|k| k.kid.as_deref().map_or("-".into(), shown_kid)).collect();
    if keys.len() > 8 {
        names.push(format!("and {} more", keys.len() - 8));
    }
    names.join(", ")
}

impl JwksKeys {
    /// Fetches the set (an error here should stop the server: it could verify no token), then
    /// keeps it fresh in a background task until `stop` resolves. Must be called inside a tokio
    /// runtime.
    pub async fn start(config: JwksConfig, stop: impl Future<Output = ()> + Send + 'static) -> Result<Self, JwksError> {
        let fetcher = Fetcher::new(&config)?;
        let (keys, mut seen) = fetcher.fetch().await?;
        tracing::info!(url = %config.url, keys = keys.len(), kids = %kids(&keys), "JWKS fetched");
        let shared = Arc::new(Shared {
            url: config.url.clone(),
            min_refetch: config.min_refetch,
            current: RwLock::new(Arc::new(keys)),
            wake: tokio::sync::Notify::new(),
        });
        let this = Self { shared: shared.clone() };
        let (refresh, min_refetch) = (config.refresh, config.min_refetch);
        tokio::spawn(async move {
            tokio::pin!(stop);
            let mut last = tokio::time::Instant::now();
            loop {
                let regular = refresh.map(|every| last + every);
                let regular_due = async {
                    match regular {
                        Some(at) => tokio::time::sleep_until(at).await,
                        None => std::future::pending().await,
                    }
                };
                let woken = tokio::select! {
                    () = &mut stop => return,
                    () = regular_due => false,
                    () = shared.wake.notified() => true,
                };
                if woken {
                    // However many unknown kids asked: one fetch, not before the minimum
                    // interval (and not after the regular one).
                    let early = last + min_refetch;
                    let at = regular.map_or(early, |r| r.min(early));
                    tokio::select! {
                        () = &mut stop => return,
                        () = tokio::time::sleep_until(at) => {}
                    }
                }
                last = tokio::time::Instant::now();
                match fetcher.fetch().await {
                    Ok((keys, hash)) => {
                        if hash != seen {
                            tracing::info!(url = %fetcher.url, keys = keys.len(), kids = %kids(&keys), "JWKS changed: the new keys are in force");
                            seen = hash;
                        }
                        let keys = Arc::new(keys);
                        match shared.current.write() {
                            Ok(mut g) => *g = keys,
                            Err(poisoned) => *poisoned.into_inner() = keys,
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "JWKS fetch failed: the last good key set stays in force"),
                }
            }
        });
        Ok(this)
    }

    /// The keys in force now.
    pub(crate) fn keys(&self) -> Arc<Vec<Key>> {
        match self.shared.current.read() {
            Ok(g) => g.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    /// A token named a `kid` the set lacks: fetch again soon (at most once per minimum interval).
    pub(crate) fn unknown_kid(&self) {
        self.shared.wake.notify_one();
    }

    /// Why a token's `kid` is refused (a message for the client).
    pub(crate) fn unknown_kid_message(&self, kid: &str, keys: &[Key]) -> String {
        format!(
            "the JWT's key id (`kid`) {} is not in the identity provider's key set ({}, kids: {}); the set is \
             fetched again at most every {} ms: if the provider has just rotated its keys, retry shortly",
            shown_kid(kid),
            self.shared.url,
            kids(keys),
            self.shared.min_refetch.as_millis()
        )
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn only_https_or_loopback_http_unless_insecure() {
        let t = parse_url("https://idp.example/realms/x/certs?a=1", false).unwrap();
        assert_eq!(
            (t.https, t.host.as_str(), t.port, t.path.as_str()),
            (true, "idp.example", 443, "/realms/x/certs?a=1")
        );
        assert_eq!(parse_url("http://127.0.0.1:8080/jwks", false).unwrap().port, 8080);
        assert!(parse_url("http://[::1]:9/jwks", false).is_ok());
        assert!(parse_url("http://localhost/jwks", false).is_ok());
        let e = parse_url("http://idp.example/jwks", false).unwrap_err();
        assert!(matches!(e, JwksError::Plaintext { .. }) && e.to_string().contains("--insecure"), "{e}");
        assert!(parse_url("http://idp.example/jwks", true).is_ok());
        for bad in ["ftp://idp/jwks", "idp.example/jwks", "https://user:pw@idp.example/jwks", "not a url"] {
            assert!(matches!(parse_url(bad, true), Err(JwksError::Url { .. })), "{bad}");
        }
    }

    fn b64u(bytes: &[u8]) -> String {
        URL_SAFE_NO_PAD.encode(bytes)
    }

    #[test]
    fn keys_are_taken_by_type_and_curve_and_the_rest_skipped() {
        let ec = rcgen::KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256).unwrap();
        let raw = ec.public_key_raw();
        let (x, y) = (b64u(&raw[1..33]), b64u(&raw[33..65]));
        let ed = rcgen::KeyPair::generate_for(&rcgen::PKCS_ED25519).unwrap();
        let set = serde_json::json!({"keys": [
            {"kty": "EC", "crv": "P-256", "kid": "ec", "x": x, "y": y, "use": "sig", "alg": "ES256"},
            {"kty": "OKP", "crv": "Ed25519", "kid": "ed", "x": b64u(ed.public_key_raw())},
            {"kty": "RSA", "kid": "rsa", "n": b64u(&[0xc5; 256]), "e": "AQAB"},
            {"kty": "oct", "kid": "hmac", "k": "c2VjcmV0"},
            {"kty": "EC", "crv": "P-256", "kid": "enc", "x": x, "y": y, "use": "enc"},
            {"kty": "EC", "crv": "P-521", "kid": "p521", "x": x, "y": y},
            {"kty": "EC", "crv": "P-384", "kid": "short", "x": x, "y": y},
            {"kty": "RSA", "kid": "small", "n": b64u(&[0xc5; 128]), "e": "AQAB"},
            {"kty": "EC", "crv": "P-256", "kid": "wrong-alg", "x": x, "y": y, "alg": "RS256"},
            {"kty": "XYZ"},
            "not an object",
        ]});
        let keys = parse_set(set.to_string().as_bytes()).unwrap();
        let taken: Vec<_> = keys.iter().map(|k| (k.kid.as_deref().unwrap(), k.kind, k.algorithms.len())).collect();
        assert_eq!(taken, [("ec", "ec-p256", 1), ("ed", "ed25519", 1), ("rsa", "rsa", 6)]);

        let e = parse_set(br#"{"keys": [{"kty": "oct", "k": "c2VjcmV0"}]}"#).unwrap_err();
        assert!(matches!(&e, SetError::NoUsableKey(s) if s.contains("HMAC")), "{e:?}");
        assert!(matches!(parse_set(b"<html>oops</html>"), Err(SetError::NotASet(_))));
        assert!(matches!(parse_set(br#"{"keys": {}}"#), Err(SetError::NotASet(_))));
        let many = serde_json::json!({"keys": vec![serde_json::json!({"kty": "XYZ"}); MAX_JWKS_KEYS + 1]});
        assert!(matches!(parse_set(many.to_string().as_bytes()), Err(SetError::NotASet(m)) if m.contains("at most")));
        assert_eq!(shown_kid(&"k".repeat(100)), format!("{:?}...", "k".repeat(64)));
    }
}
