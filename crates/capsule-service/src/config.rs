//! Typed server configuration shared by every service.
//!
//! Services `#[command(flatten)]` [`ServerArgs`] into their own clap `Args`, so every binary has
//! the same flags and environment variables. Environment variable names are generic
//! (`CAPSULE_GRPC_ADDR`, ...): each service runs in its own deployment with its own
//! environment; an all-in-one process builds the configs in code instead.

use std::net::SocketAddr;
use std::time::Duration;

/// Default gRPC listen address.
pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
/// Default HTTP/2 `SETTINGS_MAX_CONCURRENT_STREAMS` per connection.
pub const DEFAULT_MAX_CONCURRENT_STREAMS: u32 = 64;
/// Default largest decoded (and encoded) message, bytes (tonic's own default is 4 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;
/// Default time given to open streams to finish after shutdown is asked for, milliseconds.
pub const DEFAULT_SHUTDOWN_GRACE_MS: u64 = 5_000;
/// Default interval of the server's HTTP/2 keepalive pings on each connection, milliseconds
/// (0: none). A client whose connection is gone (its host crashed, a network cut) stops
/// answering them, and the connection and its streams are closed.
pub const DEFAULT_HTTP2_KEEPALIVE_INTERVAL_MS: u64 = 30_000;
/// Default time a keepalive ping may wait for its acknowledgement before the connection is
/// closed, milliseconds.
pub const DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_MS: u64 = 20_000;

/// Default interval of the checks for changed certificates and credentials, milliseconds.
pub const DEFAULT_RELOAD_INTERVAL_MS: u64 = 10_000;

/// Where and how a service listens.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
#[command(group(clap::ArgGroup::new("jwt_keys").args(["auth_jwt_key", "auth_jwks_url"])))]
pub struct ServerArgs {
    /// gRPC listen address (port 0: any free port; the bound address is logged).
    #[arg(long = "grpc-addr", env = "CAPSULE_GRPC_ADDR", default_value = DEFAULT_GRPC_ADDR)]
    pub grpc_addr: SocketAddr,
    /// Prometheus metrics address (HTTP, `GET /metrics`); off when absent.
    #[arg(long = "metrics-addr", env = "CAPSULE_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,
    /// HTTP/2 concurrent streams allowed per connection.
    #[arg(long, env = "CAPSULE_MAX_CONCURRENT_STREAMS", default_value_t = DEFAULT_MAX_CONCURRENT_STREAMS)]
    pub max_concurrent_streams: u32,
    /// Largest gRPC message accepted or sent, bytes.
    #[arg(long, env = "CAPSULE_MAX_MESSAGE_BYTES", default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
    /// After shutdown is asked for, how long open streams may take to finish, milliseconds.
    #[arg(long, env = "CAPSULE_SHUTDOWN_GRACE_MS", default_value_t = DEFAULT_SHUTDOWN_GRACE_MS)]
    pub shutdown_grace_ms: u64,
    /// Interval of HTTP/2 keepalive pings on each client connection, milliseconds (0: none).
    #[arg(long, env = "CAPSULE_HTTP2_KEEPALIVE_INTERVAL_MS", default_value_t = DEFAULT_HTTP2_KEEPALIVE_INTERVAL_MS)]
    pub http2_keepalive_interval_ms: u64,
    /// Time a keepalive ping may wait for its acknowledgement before the connection is closed,
    /// milliseconds.
    #[arg(long, env = "CAPSULE_HTTP2_KEEPALIVE_TIMEOUT_MS", default_value_t = DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_MS)]
    pub http2_keepalive_timeout_ms: u64,
    /// Token file (`IDENTITY SCOPES sha256:HEX` per line, see `capsule_service::auth`): every
    /// call but health then needs `authorization: Bearer <token>` with the method's scope.
    /// Unset: no authentication (loopback development only).
    #[arg(long, env = "CAPSULE_AUTH_TOKENS")]
    pub auth_tokens: Option<std::path::PathBuf>,
    /// PEM file of the identity provider's public key(s) (RSA, EC or Ed25519; several for a
    /// rotation): bearer tokens shaped like a JWT are verified against them (see
    /// `capsule_service::jwt`). May be given with or without `--auth-tokens`.
    #[arg(long, env = "CAPSULE_AUTH_JWT_KEY")]
    pub auth_jwt_key: Option<std::path::PathBuf>,
    /// URL of the identity provider's JSON Web Key Set (its `jwks_uri`; https, or http to a
    /// loopback address unless `--insecure`): bearer tokens shaped like a JWT are verified
    /// against its keys, selected by `kid` (see `capsule_service::jwks`). Fetched at start (the
    /// server does not start without it), then every `--reload-interval-ms`; instead of
    /// `--auth-jwt-key`.
    #[arg(long, env = "CAPSULE_AUTH_JWKS_URL")]
    pub auth_jwks_url: Option<String>,
    /// CA certificate(s) (PEM) the JWKS server's certificate must chain to (default: the
    /// system's CA bundle).
    #[arg(long, env = "CAPSULE_AUTH_JWKS_CA", requires = "auth_jwks_url")]
    pub auth_jwks_ca: Option<std::path::PathBuf>,
    /// Shortest time between two early JWKS fetches asked for by tokens whose `kid` is not in
    /// the set, milliseconds.
    #[arg(long, env = "CAPSULE_AUTH_JWKS_MIN_REFETCH_MS", default_value_t = crate::jwks::DEFAULT_JWKS_MIN_REFETCH_MS)]
    pub auth_jwks_min_refetch_ms: u64,
    /// The `iss` claim every JWT must carry.
    #[arg(long, env = "CAPSULE_AUTH_JWT_ISSUER", requires = "jwt_keys")]
    pub auth_jwt_issuer: Option<String>,
    /// An audience (`aud`) every JWT must list.
    #[arg(long, env = "CAPSULE_AUTH_JWT_AUDIENCE", requires = "jwt_keys")]
    pub auth_jwt_audience: Option<String>,
    /// How often the certificate, key, client CA, token file and JWT keys are checked for
    /// changes and reloaded, and the JWKS fetched again, milliseconds (0: read once at start).
    #[arg(long, env = "CAPSULE_RELOAD_INTERVAL_MS", default_value_t = DEFAULT_RELOAD_INTERVAL_MS)]
    pub reload_interval_ms: u64,
    /// TLS certificate (PEM, chain allowed): the server then speaks TLS only.
    #[arg(long, env = "CAPSULE_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// Private key of `--tls-cert` (PEM).
    #[arg(long, env = "CAPSULE_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// CA certificate (PEM) client certificates must chain to: mutual TLS, a client without
    /// one is refused during the handshake.
    #[arg(long, env = "CAPSULE_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<std::path::PathBuf>,
    /// Serve plaintext on an address other than loopback (only behind a TLS-terminating proxy
    /// or in an isolated test network), and allow an `http://` `--auth-jwks-url` to a host other
    /// than loopback; without it, both are refused.
    #[arg(long, env = "CAPSULE_INSECURE")]
    pub insecure: bool,
}

impl ServerArgs {
    /// Loopback, port 0 for gRPC (and for metrics when `with_metrics`): what tests use.
    pub fn loopback_any_port(with_metrics: bool) -> Self {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        Self { grpc_addr: any, metrics_addr: with_metrics.then_some(any), ..Self::default() }
    }

    /// The shutdown grace period.
    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_millis(self.shutdown_grace_ms)
    }

    /// The HTTP/2 keepalive interval, `None` when pings are off.
    pub fn http2_keepalive_interval(&self) -> Option<Duration> {
        (self.http2_keepalive_interval_ms > 0).then(|| Duration::from_millis(self.http2_keepalive_interval_ms))
    }

    /// The reload interval, `None` when files are read once.
    pub fn reload_interval(&self) -> Option<Duration> {
        (self.reload_interval_ms > 0).then(|| Duration::from_millis(self.reload_interval_ms))
    }

    /// The JWKS settings, when `--auth-jwks-url` is given.
    pub fn jwks_config(&self) -> Option<crate::jwks::JwksConfig> {
        self.auth_jwks_url.as_ref().map(|url| crate::jwks::JwksConfig {
            ca: self.auth_jwks_ca.clone(),
            min_refetch: Duration::from_millis(self.auth_jwks_min_refetch_ms),
            insecure: self.insecure,
            ..crate::jwks::JwksConfig::new(url.clone(), self.reload_interval())
        })
    }

    /// The HTTP/2 keepalive timeout (at least 1 ms).
    pub fn http2_keepalive_timeout(&self) -> Duration {
        Duration::from_millis(self.http2_keepalive_timeout_ms.max(1))
    }
}

impl Default for ServerArgs {
    fn default() -> Self {
        Self {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_addr: None,
            max_concurrent_streams: DEFAULT_MAX_CONCURRENT_STREAMS,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            shutdown_grace_ms: DEFAULT_SHUTDOWN_GRACE_MS,
            http2_keepalive_interval_ms: DEFAULT_HTTP2_KEEPALIVE_INTERVAL_MS,
            http2_keepalive_timeout_ms: DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_MS,
            auth_tokens: None,
            auth_jwt_key: None,
            auth_jwks_url: None,
            auth_jwks_ca: None,
            auth_jwks_min_refetch_ms: crate::jwks::DEFAULT_JWKS_MIN_REFETCH_MS,
            auth_jwt_issuer: None,
            auth_jwt_audience: None,
            reload_interval_ms: DEFAULT_RELOAD_INTERVAL_MS,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            insecure: false,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        server: ServerArgs,
    }

    #[test]
    fn defaults_match_the_constants() {
        let cli = Cli::try_parse_from(["x"]).unwrap();
        assert_eq!(cli.server.grpc_addr, DEFAULT_GRPC_ADDR.parse().unwrap());
        assert_eq!(cli.server, ServerArgs { grpc_addr: cli.server.grpc_addr, ..ServerArgs::default() });
        let cli = Cli::try_parse_from(["x", "--grpc-addr", "0.0.0.0:0", "--metrics-addr", "127.0.0.1:9100"]).unwrap();
        assert_eq!(cli.server.grpc_addr.port(), 0);
        assert_eq!(cli.server.metrics_addr.unwrap().port(), 9100);
        assert_eq!(cli.server.http2_keepalive_interval(), Some(Duration::from_secs(30)));
        assert_eq!(cli.server.http2_keepalive_timeout(), Duration::from_secs(20));
        let cli =
            Cli::try_parse_from(["x", "--http2-keepalive-interval-ms", "0", "--http2-keepalive-timeout-ms", "500"])
                .unwrap();
        assert_eq!(cli.server.http2_keepalive_interval(), None);
        assert_eq!(cli.server.http2_keepalive_timeout(), Duration::from_millis(500));
    }

    #[test]
    fn jwt_keys_come_from_a_pem_file_or_a_jwks_url_not_both() {
        use clap::CommandFactory as _;
        Cli::command().debug_assert();
        let cli =
            Cli::try_parse_from(["x", "--auth-jwks-url", "https://idp/certs", "--auth-jwt-issuer", "idp"]).unwrap();
        let jwks = cli.server.jwks_config().unwrap();
        assert_eq!((jwks.url.as_str(), jwks.refresh), ("https://idp/certs", Some(Duration::from_secs(10))));
        assert!(Cli::try_parse_from(["x", "--auth-jwt-key", "k.pem", "--auth-jwt-audience", "a"]).is_ok());
        assert!(Cli::try_parse_from(["x", "--auth-jwt-key", "k.pem", "--auth-jwks-url", "https://idp/certs"]).is_err());
        assert!(Cli::try_parse_from(["x", "--auth-jwt-issuer", "idp"]).is_err(), "an issuer needs keys");
        assert!(Cli::try_parse_from(["x", "--auth-jwks-ca", "ca.pem"]).is_err(), "a JWKS CA needs a JWKS URL");
    }
}
