//! The cluster in one process: every service started on loopback (or the given host), each on
//! its own port, fusion configured to reach preprocess and magloc, each health-checked before
//! [`Cluster::start`] returns.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::time::Duration;

use capsule_service::{ServerArgs, ServerHandle};

use crate::ClusterError;
use crate::client::connect_with;
use crate::health::wait_serving;
use capsule_service::tls::ClientTls;

/// How long a freshly started service may take to report SERVING.
pub const HEALTH_TIMEOUT: Duration = Duration::from_secs(30);

/// Where the services listen and what they serve. Port 0 picks a free port.
#[derive(Debug, Clone)]
pub struct ClusterConfig {
    pub host: IpAddr,
    pub preprocess_port: u16,
    pub magloc_port: u16,
    pub fusion_port: u16,
    /// Model registry directory (bundles by version) fusion loads.
    pub models_dir: PathBuf,
    /// Where fusion records sessions.
    pub data_dir: PathBuf,
    /// Concurrent fusion sessions; beyond, RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Serve Prometheus metrics on a port of its own for each service (port 0).
    pub metrics: bool,
    /// Time open streams get after shutdown is asked for, ms.
    pub shutdown_grace_ms: u64,
    /// Fusion answers every frame (non-keyframes with the latest pose), not only keyframes.
    pub estimate_every_frame: bool,
    /// Token file every service checks bearer tokens against (`capsule_service::auth`); fusion
    /// passes each client's token on to preprocess and magloc. `None`: no authentication.
    pub auth_tokens: Option<PathBuf>,
    /// JWTs of an identity provider every service accepts (`capsule_service::jwt`): the
    /// provider's keys, and the issuer and audience tokens must name.
    pub auth_jwt: Option<JwtSettings>,
    /// Directory with `ca.pem`, `server.pem`, `server.key` (`capsule certs`): every service
    /// speaks TLS with that certificate; preprocess and magloc require a client certificate
    /// from that CA (mutual TLS), which fusion presents (the same certificate). `None`:
    /// plaintext (loopback only, or `insecure`).
    pub tls_dir: Option<PathBuf>,
    /// Allow plaintext on an address other than loopback (`--insecure`).
    pub insecure: bool,
    /// Fusion's live view for the Foxglove app (`--foxglove-addr`; loopback unless
    /// `insecure`). `None`: off.
    pub foxglove_addr: Option<SocketAddr>,
}

/// Where the services get an identity provider's JWT keys, and what tokens must name.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct JwtSettings {
    /// PEM file of the provider's public key(s) (`--auth-jwt-key`).
    pub public_keys: Option<PathBuf>,
    /// The provider's JSON Web Key Set URL (`--auth-jwks-url`), instead of `public_keys`.
    pub jwks_url: Option<String>,
    /// CA the JWKS server's certificate chains to (`--auth-jwks-ca`; default: the system's).
    pub jwks_ca: Option<PathBuf>,
    /// The `iss` every token must carry.
    pub issuer: Option<String>,
    /// An `aud` every token must list.
    pub audience: Option<String>,
}

impl ClusterConfig {
    /// Loopback, free ports: what the demo and the tests use.
    pub fn loopback(models_dir: PathBuf, data_dir: PathBuf) -> Self {
        Self {
            host: IpAddr::V4(Ipv4Addr::LOCALHOST),
            preprocess_port: 0,
            magloc_port: 0,
            fusion_port: 0,
            models_dir,
            data_dir,
            max_sessions: 16,
            metrics: false,
            shutdown_grace_ms: 1_000,
            estimate_every_frame: false,
            auth_tokens: None,
            auth_jwt: None,
            tls_dir: None,
            insecure: false,
            foxglove_addr: None,
        }
    }

    /// The client side of the cluster's TLS (the CA, and the services' certificate as the
    /// client identity); empty without `tls_dir`.
    pub fn client_tls(&self) -> ClientTls {
        match &self.tls_dir {
            Some(dir) => ClientTls {
                ca: Some(dir.join("ca.pem")),
                cert: Some(dir.join("server.pem")),
                key: Some(dir.join("server.key")),
                domain: None,
            },
            None => ClientTls::default(),
        }
    }

    fn server_args_mtls(&self, port: u16, mutual: bool) -> ServerArgs {
        let mut args = self.server_args(port);
        if let Some(dir) = &self.tls_dir {
            args.tls_cert = Some(dir.join("server.pem"));
            args.tls_key = Some(dir.join("server.key"));
            args.tls_client_ca = mutual.then(|| dir.join("ca.pem"));
        }
        args.insecure = self.insecure;
        args
    }

    fn server_args(&self, port: u16) -> ServerArgs {
        // Metrics carry no authentication: loopback only, whatever interface gRPC binds.
        let metrics = self.metrics.then_some(SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 0));
        ServerArgs {
            grpc_addr: SocketAddr::new(self.host, port),
            metrics_addr: metrics,
            shutdown_grace_ms: self.shutdown_grace_ms,
            auth_tokens: self.auth_tokens.clone(),
            auth_jwt_key: self.auth_jwt.as_ref().and_then(|j| j.public_keys.clone()),
            auth_jwks_url: self.auth_jwt.as_ref().and_then(|j| j.jwks_url.clone()),
            auth_jwks_ca: self.auth_jwt.as_ref().and_then(|j| j.jwks_ca.clone()),
            auth_jwt_issuer: self.auth_jwt.as_ref().and_then(|j| j.issuer.clone()),
            auth_jwt_audience: self.auth_jwt.as_ref().and_then(|j| j.audience.clone()),
            ..ServerArgs::default()
        }
    }
}

/// The running services. Dropping it does not stop them: call [`Cluster::shutdown_and_wait`].
#[derive(Debug)]
pub struct Cluster {
    pub preprocess: ServerHandle,
    pub magloc: ServerHandle,
    pub fusion: ServerHandle,
    /// How clients reach the services (TLS settings; empty for plaintext).
    pub client_tls: ClientTls,
}

/// `http://addr`, the URL a client connects to.
pub fn url_of(addr: SocketAddr) -> String {
    format!("http://{addr}")
}

/// `https://addr` with TLS, else `http://addr`.
pub fn url_with(addr: SocketAddr, tls: bool) -> String {
    if tls { format!("https://{addr}") } else { url_of(addr) }
}

impl Cluster {
    /// Starts preprocess and magloc, then fusion pointed at them, and waits until each reports
    /// SERVING.
    pub async fn start(config: &ClusterConfig) -> Result<Self, ClusterError> {
        let preprocess = capsule_preprocess_service::serve(
            capsule_preprocess_service::Config {
                server: config.server_args_mtls(config.preprocess_port, true),
                ..capsule_preprocess_service::Config::default()
            },
            std::future::pending(),
        )
        .await
        .map_err(|source| ClusterError::Start { service: "preprocess", source })?;
        let magloc = capsule_magloc_service::serve(
            capsule_magloc_service::Config {
                server: config.server_args_mtls(config.magloc_port, true),
                ..capsule_magloc_service::Config::default()
            },
            std::future::pending(),
        )
        .await
        .map_err(|source| ClusterError::Start { service: "magloc", source })?;
        let tls = config.tls_dir.is_some();
        let fusion_config = crate::fusion_glue::config(
            config.server_args_mtls(config.fusion_port, false),
            &url_with(preprocess.local_addr(), tls),
            &url_with(magloc.local_addr(), tls),
            config,
        );
        let fusion = crate::fusion_glue::serve(fusion_config)
            .await
            .map_err(|source| ClusterError::Start { service: "fusion", source })?;
        let me = Self { preprocess, magloc, fusion, client_tls: config.client_tls() };
        for (name, handle) in me.services() {
            let url = url_with(handle.local_addr(), tls);
            wait_serving(connect_with(&url, &me.client_tls).await?, &url, name, HEALTH_TIMEOUT).await?;
        }
        Ok(me)
    }

    /// Each service's full gRPC name and handle.
    pub fn services(&self) -> [(&'static str, &ServerHandle); 3] {
        [
            ("capsule.v1.Preprocess", &self.preprocess),
            ("capsule.v1.MagneticLocalizer", &self.magloc),
            ("capsule.v1.Fusion", &self.fusion),
        ]
    }

    pub fn fusion_url(&self) -> String {
        url_with(self.fusion.local_addr(), self.client_tls.is_set())
    }

    pub fn magloc_url(&self) -> String {
        url_with(self.magloc.local_addr(), self.client_tls.is_set())
    }

    pub fn preprocess_url(&self) -> String {
        url_with(self.preprocess.local_addr(), self.client_tls.is_set())
    }

    /// Asks every service to stop, fusion first (its sessions end before their downstreams).
    pub fn shutdown(&self) {
        self.fusion.shutdown();
        self.preprocess.shutdown();
        self.magloc.shutdown();
    }

    /// Stops every service and waits for each; the first error is returned.
    pub async fn shutdown_and_wait(self) -> Result<(), ClusterError> {
        self.shutdown();
        let mut first = None;
        for (name, handle) in [("fusion", self.fusion), ("preprocess", self.preprocess), ("magloc", self.magloc)] {
            if let Err(source) = handle.wait().await {
                first.get_or_insert(ClusterError::Failed { service: name, source });
            }
        }
        first.map_or(Ok(()), Err)
    }
}
