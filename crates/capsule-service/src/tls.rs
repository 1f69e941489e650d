//! Transport security: TLS (rustls, through tonic) on every server, mutual TLS where a client CA
//! is given, the rule that plaintext only binds loopback, client configurations for services
//! calling services, and a development PKI (`capsule certs`).
//!
//! A server with `--tls-cert` and `--tls-key` (PEM; the certificate file may hold the chain)
//! speaks TLS only; with `--tls-client-ca` too, it also requires a client certificate signed by
//! that CA (mutual TLS: fusion presents one to preprocess and magloc). Without a certificate the
//! server speaks plaintext h2c, which it accepts only on a loopback address unless `--insecure`
//! says the operator means it (behind a TLS-terminating proxy, in a test network).
//!
//! The server's certificate, key and client CA are re-read when they change
//! ([`crate::reload`], `--reload-interval-ms`): new connections get the new certificate, open
//! ones keep their session. A half-written rotation (a new certificate with the old key) fails to
//! build and the previous files stay in force until the rotation is complete. Client TLS
//! ([`ClientTls`]) is read when a client is built; fusion rebuilds its downstream clients when
//! those files change (its `service::downstream`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tonic::transport::{Certificate, ClientTlsConfig, Identity};

use crate::config::ServerArgs;

fn read(path: &Path, what: &str) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("cannot read the {what} {}: {e}", path.display()))
}

fn check_pem(bytes: &[u8], path: &Path, what: &str, marker: &str) -> Result<(), String> {
    let text = String::from_utf8_lossy(bytes);
    if !text.contains("-----BEGIN ") || !text.contains(marker) {
        return Err(format!(
            "the {what} {} is not PEM (expected a `-----BEGIN ...{marker}` block; `capsule certs` makes a \
             development set)",
            path.display()
        ));
    }
    Ok(())
}

/// A PEM certificate (chain) and its private key, read and checked.
pub fn identity(cert: &Path, key: &Path) -> Result<Identity, String> {
    let cert_pem = read(cert, "certificate")?;
    check_pem(&cert_pem, cert, "certificate", "CERTIFICATE-----")?;
    let key_pem = read(key, "private key")?;
    check_pem(&key_pem, key, "private key", "PRIVATE KEY-----")?;
    Ok(Identity::from_pem(cert_pem, key_pem))
}

/// A PEM CA certificate (bundle), read and checked.
pub fn ca_certificate(path: &Path) -> Result<Certificate, String> {
    let pem = read(path, "CA certificate")?;
    check_pem(&pem, path, "CA certificate", "CERTIFICATE-----")?;
    Ok(Certificate::from_pem(pem))
}

/// The files a TLS server is built from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    /// Client CA: mutual TLS when set.
    pub client_ca: Option<PathBuf>,
}

fn tls_err(e: impl std::fmt::Display) -> String {
    format!("TLS configuration: {e}")
}

impl ServerTlsFiles {
    /// Every file, for the reload watcher.
    pub fn paths(&self) -> Vec<PathBuf> {
        let mut p = vec![self.cert.clone(), self.key.clone()];
        p.extend(self.client_ca.clone());
        p
    }

    /// Reads the files into a rustls server configuration (HTTP/2 by ALPN, the ring provider
    /// tonic uses; client certificates verified against the client CA when set).
    pub fn build(&self) -> Result<rustls::ServerConfig, String> {
        use rustls::pki_types::pem::PemObject as _;
        use rustls::pki_types::{CertificateDer, PrivateKeyDer};
        let cert_pem = read(&self.cert, "certificate")?;
        check_pem(&cert_pem, &self.cert, "certificate", "CERTIFICATE-----")?;
        let key_pem = read(&self.key, "private key")?;
        check_pem(&key_pem, &self.key, "private key", "PRIVATE KEY-----")?;
        let chain = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| format!("the certificate {}: {e}", self.cert.display()))?;
        let key = PrivateKeyDer::from_pem_slice(&key_pem)
            .map_err(|e| format!("the private key {}: {e}", self.key.display()))?;
        // ring, as tonic's `tls-ring` feature (rustls 0.23.48 deprecates it only for lacking
        // post-quantum key exchange; aws-lc-rs would need a C and CMake build here).
        #[allow(deprecated)]
        let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
        let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()
            .map_err(tls_err)?;
        let builder = match &self.client_ca {
            Some(ca) => {
                let pem = read(ca, "CA certificate")?;
                check_pem(&pem, ca, "CA certificate", "CERTIFICATE-----")?;
                let mut roots = rustls::RootCertStore::empty();
                for c in CertificateDer::pem_slice_iter(&pem) {
                    let c = c.map_err(|e| format!("the CA certificate {}: {e}", ca.display()))?;
                    roots.add(c).map_err(|e| format!("the CA certificate {}: {e}", ca.display()))?;
                }
                let verifier =
                    rustls::server::WebPkiClientVerifier::builder_with_provider(std::sync::Arc::new(roots), provider)
                        .build()
                        .map_err(tls_err)?;
                builder.with_client_cert_verifier(verifier)
            }
            None => builder.with_no_client_auth(),
        };
        let mut config = builder.with_single_cert(chain, key).map_err(|e| {
            format!(
                "the certificate {} and the key {} do not make a server identity: {e}",
                self.cert.display(),
                self.key.display()
            )
        })?;
        config.alpn_protocols = vec![b"h2".to_vec()];
        Ok(config)
    }
}

/// Most TLS handshakes in progress at once on one server; a connection beyond is closed at once
/// (a handshake flood costs bounded CPU and memory).
pub const MAX_TLS_HANDSHAKES: usize = 256;
/// Time a client gets to complete its TLS handshake.
pub const TLS_HANDSHAKE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// The server's incoming connections over TLS: accepts on `listener`, runs each handshake in
/// its own task (at most [`MAX_TLS_HANDSHAKES`], each within [`TLS_HANDSHAKE_TIMEOUT`]) with the
/// configuration in force when the connection arrived, and yields the established ones. A failed
/// handshake is logged and dropped, never an error of the server. Ends when the stream is
/// dropped.
pub(crate) fn tls_incoming(
    listener: tokio::net::TcpListener,
    config: crate::reload::Reloadable<rustls::ServerConfig>,
) -> tokio_stream::wrappers::ReceiverStream<Result<TlsStream, std::io::Error>> {
    incoming_with(listener, move || config.get())
}

/// A server's rustls configuration (what [`ServerTlsFiles::build`] makes).
pub type ServerConfig = rustls::ServerConfig;

/// A server-side TLS connection over TCP.
pub type TlsStream = tokio_rustls::server::TlsStream<tokio::net::TcpStream>;

/// As the gRPC server's incoming connections, for an HTTP/1.1 listener of the same service
/// (fusion's HTTP/JSON API): the same reloaded configuration — certificate, key, client CA and
/// so mutual TLS when the gRPC side requires it — with ALPN `http/1.1` instead of `h2`. A
/// rotation the gRPC side takes is taken here for the next connection too.
pub fn http1_tls_incoming(
    listener: tokio::net::TcpListener,
    config: crate::reload::Reloadable<rustls::ServerConfig>,
) -> tokio_stream::wrappers::ReceiverStream<Result<TlsStream, std::io::Error>> {
    // The derived configuration, kept while the gRPC one in force is the same.
    type Cache = Option<(std::sync::Arc<rustls::ServerConfig>, std::sync::Arc<rustls::ServerConfig>)>;
    let cache: std::sync::Mutex<Cache> = std::sync::Mutex::new(None);
    incoming_with(listener, move || {
        let current = config.get();
        let mut cache = cache.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((source, derived)) = cache.as_ref()
            && std::sync::Arc::ptr_eq(source, &current)
        {
            return derived.clone();
        }
        let mut http1 = (*current).clone();
        http1.alpn_protocols = vec![b"http/1.1".to_vec()];
        let derived = std::sync::Arc::new(http1);
        *cache = Some((current, derived.clone()));
        derived
    })
}

fn incoming_with(
    listener: tokio::net::TcpListener,
    config: impl Fn() -> std::sync::Arc<rustls::ServerConfig> + Send + 'static,
) -> tokio_stream::wrappers::ReceiverStream<Result<TlsStream, std::io::Error>> {
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let handshakes = std::sync::Arc::new(tokio::sync::Semaphore::new(MAX_TLS_HANDSHAKES));
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = tokio::select! {
                r = listener.accept() => match r {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of descriptors and the like: back off instead of spinning.
                        tracing::warn!(error = %e, "accept failed");
                        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                        continue;
                    }
                },
                () = tx.closed() => return,
            };
            let _ = tcp.set_nodelay(true);
            let Ok(permit) = handshakes.clone().try_acquire_owned() else {
                tracing::warn!(%peer, "too many TLS handshakes in progress: connection closed");
                continue;
            };
            let acceptor = tokio_rustls::TlsAcceptor::from(config());
            let tx = tx.clone();
            tokio::spawn(async move {
                let _permit = permit;
                match tokio::time::timeout(TLS_HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await {
                    Ok(Ok(tls)) => {
                        let _ = tx.send(Ok(tls)).await;
                    }
                    Ok(Err(e)) => tracing::info!(%peer, error = %e, "TLS handshake failed"),
                    Err(_) => tracing::info!(%peer, "TLS handshake timed out"),
                }
            });
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Whether `addr` is a loopback address (plaintext is allowed there).
pub fn is_loopback(addr: &SocketAddr) -> bool {
    addr.ip().is_loopback()
}

impl ServerArgs {
    /// The server's TLS files (`None`: plaintext), after the transport rules: a certificate
    /// needs its key (and the other way round), a client CA needs a certificate, and plaintext on
    /// an address other than loopback needs `--insecure`. The files themselves are read by
    /// [`ServerTlsFiles::build`] (once at start, then on every change).
    pub fn server_tls(&self) -> Result<Option<ServerTlsFiles>, String> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                Ok(Some(ServerTlsFiles { cert: cert.clone(), key: key.clone(), client_ca: self.tls_client_ca.clone() }))
            }
            (Some(_), None) | (None, Some(_)) => {
                Err("--tls-cert and --tls-key go together: give both (PEM files) or neither".into())
            }
            (None, None) => {
                if self.tls_client_ca.is_some() {
                    return Err("--tls-client-ca (mutual TLS) needs the server's own --tls-cert and --tls-key".into());
                }
                if !is_loopback(&self.grpc_addr) && !self.insecure {
                    return Err(format!(
                        "refusing to serve plaintext on {}: that address is reachable from other machines and \
                         the traffic (medical data, bearer tokens) would be readable on the wire. Give \
                         --tls-cert/--tls-key (`capsule certs --out DIR` makes a development set), bind a loopback \
                         address, or pass --insecure if a TLS-terminating proxy is in front",
                        self.grpc_addr
                    ));
                }
                Ok(None)
            }
        }
    }
}

/// How a service (or a client tool) reaches another over TLS.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// CA certificate the server's certificate must chain to (PEM).
    pub ca: Option<PathBuf>,
    /// This client's certificate and key, for a server requiring mutual TLS (PEM).
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
    /// The name the server's certificate must carry (default: the URL's host).
    pub domain: Option<String>,
}

impl ClientTls {
    /// Whether any TLS setting is given.
    pub fn is_set(&self) -> bool {
        self.ca.is_some() || self.cert.is_some() || self.key.is_some()
    }

    /// tonic's client configuration; `None` when nothing is set (plaintext).
    pub fn config(&self) -> Result<Option<ClientTlsConfig>, String> {
        if !self.is_set() {
            return Ok(None);
        }
        let mut config = ClientTlsConfig::new();
        if let Some(ca) = &self.ca {
            config = config.ca_certificate(ca_certificate(ca)?);
        }
        match (&self.cert, &self.key) {
            (Some(c), Some(k)) => config = config.identity(identity(c, k)?),
            (None, None) => {}
            _ => return Err("a client certificate needs its key (and the other way round)".into()),
        }
        if let Some(d) = &self.domain {
            config = config.domain_name(d.clone());
        }
        Ok(Some(config))
    }
}

/// A development PKI: a CA, a server certificate for the given hosts, a client certificate.
#[derive(Debug, Clone)]
pub struct DevPki {
    pub ca_pem: String,
    pub ca_key_pem: String,
    pub server_pem: String,
    pub server_key_pem: String,
    pub client_pem: String,
    pub client_key_pem: String,
}

/// Civil date (year, month, day) of a Unix day number (Howard Hinnant's algorithm).
fn civil_from_days(days: i64) -> (i32, u8, u8) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u8;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u8;
    let y = (yoe + era * 400 + i64::from(m <= 2)) as i32;
    (y, m, d)
}

/// Validity of the development certificates: from yesterday, for `days`.
fn validity(params: &mut rcgen::CertificateParams, days: i64) {
    let today =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| (d.as_secs() / 86_400) as i64);
    let (y, m, d) = civil_from_days(today - 1);
    params.not_before = rcgen::date_time_ymd(y, m, d);
    let (y, m, d) = civil_from_days(today + days);
    params.not_after = rcgen::date_time_ymd(y, m, d);
}

/// Days the development certificates are valid.
pub const DEV_CERT_DAYS: i64 = 365;

/// Makes a development PKI: a CA (`capsule dev CA`), a server certificate valid for `hosts`
/// (DNS names or IP addresses; for example `localhost`, `127.0.0.1`) with server and client
/// authentication (the services use one certificate both to serve and to call each other), and
/// a client certificate named `client_name`. Keys are ECDSA P-256; valid [`DEV_CERT_DAYS`].
pub fn dev_pki(hosts: &[String], client_name: &str) -> Result<DevPki, String> {
    use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose};
    let err = |e: rcgen::Error| format!("cannot make the development certificates: {e}");
    if hosts.is_empty() {
        return Err("the server certificate needs at least one host name or address".into());
    }
    let ca_key = KeyPair::generate().map_err(err)?;
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).map_err(err)?;
    ca_params.distinguished_name.push(DnType::CommonName, "capsule development CA");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut ca_params, DEV_CERT_DAYS);
    let ca = ca_params.self_signed(&ca_key).map_err(err)?;

    let server_key = KeyPair::generate().map_err(err)?;
    let mut server_params = CertificateParams::new(hosts.to_vec()).map_err(err)?;
    server_params.distinguished_name.push(DnType::CommonName, hosts[0].clone());
    server_params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    server_params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    validity(&mut server_params, DEV_CERT_DAYS);
    let server = server_params.signed_by(&server_key, &ca, &ca_key).map_err(err)?;

    let client_key = KeyPair::generate().map_err(err)?;
    let mut client_params = CertificateParams::new(Vec::<String>::new()).map_err(err)?;
    client_params.distinguished_name.push(DnType::CommonName, client_name.to_string());
    client_params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    client_params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    validity(&mut client_params, DEV_CERT_DAYS);
    let client = client_params.signed_by(&client_key, &ca, &ca_key).map_err(err)?;

    Ok(DevPki {
        ca_pem: ca.pem(),
        ca_key_pem: ca_key.serialize_pem(),
        server_pem: server.pem(),
        server_key_pem: server_key.serialize_pem(),
        client_pem: client.pem(),
        client_key_pem: client_key.serialize_pem(),
    })
}

impl DevPki {
    /// Writes `ca.pem`, `ca.key`, `server.pem`, `server.key`, `client.pem`, `client.key` into
    /// `dir` (created; keys mode 0600 on Unix); existing files are never overwritten.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, String> {
        std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let files = [
            ("ca.pem", &self.ca_pem, false),
            ("ca.key", &self.ca_key_pem, true),
            ("server.pem", &self.server_pem, false),
            ("server.key", &self.server_key_pem, true),
            ("client.pem", &self.client_pem, false),
            ("client.key", &self.client_key_pem, true),
        ];
        if let Some((name, _, _)) = files.iter().find(|(name, _, _)| dir.join(name).exists()) {
            return Err(format!("{} exists: refusing to overwrite certificates or keys", dir.join(name).display()));
        }
        let mut written = Vec::new();
        for (name, text, secret) in files {
            let path = dir.join(name);
            let mut options = std::fs::OpenOptions::new();
            options.write(true).create_new(true);
            #[cfg(unix)]
            if secret {
                use std::os::unix::fs::OpenOptionsExt as _;
                options.mode(0o600);
            }
            #[cfg(not(unix))]
            let _ = secret;
            let mut f = options.open(&path).map_err(|e| format!("cannot create {}: {e}", path.display()))?;
            std::io::Write::write_all(&mut f, text.as_bytes())
                .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
            written.push(path);
        }
        Ok(written)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_804), (2026, 12, 17));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }

    #[test]
    fn plaintext_binds_loopback_only() {
        let mut args = ServerArgs::default();
        assert!(args.server_tls().unwrap().is_none(), "loopback plaintext is fine");
        args.grpc_addr = "0.0.0.0:50051".parse().unwrap();
        let e = args.server_tls().unwrap_err();
        assert!(e.contains("refusing to serve plaintext on 0.0.0.0:50051") && e.contains("--insecure"), "{e}");
        args.insecure = true;
        assert!(args.server_tls().unwrap().is_none());
        args.tls_client_ca = Some("ca.pem".into());
        assert!(args.server_tls().unwrap_err().contains("needs the server's own"));
        args.tls_client_ca = None;
        args.tls_cert = Some("server.pem".into());
        assert!(args.server_tls().unwrap_err().contains("go together"));
    }

    #[test]
    fn a_development_pki_is_written_once_and_read_back() {
        let dir = std::env::temp_dir().join(format!("capsule-dev-pki-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let pki = dev_pki(&["localhost".into(), "127.0.0.1".into()], "fusion").unwrap();
        let files = pki.write(&dir).unwrap();
        assert_eq!(files.len(), 6);
        assert!(pki.write(&dir).unwrap_err().contains("refusing to overwrite"));
        let args = ServerArgs {
            tls_cert: Some(dir.join("server.pem")),
            tls_key: Some(dir.join("server.key")),
            tls_client_ca: Some(dir.join("ca.pem")),
            ..ServerArgs::default()
        };
        assert!(args.server_tls().unwrap().unwrap().build().is_ok());
        let bad = ServerArgs { tls_key: Some(dir.join("server.pem")), ..args };
        let e = bad.server_tls().unwrap().unwrap().build().unwrap_err();
        assert!(e.contains("is not PEM"), "a certificate given as the key: {e}");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(dir.join("server.key")).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "keys are private: {mode:o}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
