//! `capsule serve [all|preprocess|magloc|fusion|trainer]`: runs the cluster's services.
//!
//! `all` (the default) runs every service in this process, each on its own port, fusion
//! pointed at the others; a single service takes every option of its own binary (same flags,
//! same environment variables). Ctrl-C or SIGTERM stops them gracefully: health turns NOT_SERVING, open
//! streams get the grace period to finish.

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use anyhow::Context as _;
use capsule_cluster::{Cluster, ClusterConfig, url_of};
use capsule_service::{ServerArgs, ServerHandle};
use clap::{Args, Parser, Subcommand};

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct ServeArgs {
    #[command(subcommand)]
    service: Option<ServeCommand>,
}

#[derive(Debug, Subcommand)]
enum ServeCommand {
    /// Every service in this process, on consecutive ports (the default).
    All(AllArgs),
    /// The preprocessing service alone (`capsule.v1.Preprocess`), as `capsule-preprocess`.
    Preprocess(capsule_preprocess_service::Config),
    /// The magnetic localization service alone (`capsule.v1.MagneticLocalizer`), as `capsule-magloc`.
    Magloc(capsule_magloc_service::Config),
    /// The fusion service alone (`capsule.v1.Fusion`), as `capsule-fusion`.
    Fusion(Box<capsule_fusion_service::Config>),
    /// The trainer service alone (`capsule.v1.Trainer`), as `capsule-trainer`.
    Trainer(capsule_trainer_service::Config),
}

/// Options of `capsule serve all`.
#[derive(Debug, Clone, Parser)]
#[command(name = "capsule serve all")]
pub struct AllArgs {
    /// Address every service binds to (0.0.0.0 to accept other machines).
    #[arg(long, env = "CAPSULE_HOST", default_value = "127.0.0.1")]
    host: IpAddr,
    /// Port of the Fusion service, the one clients connect to.
    #[arg(long, env = "CAPSULE_FUSION_PORT", default_value_t = 50051)]
    fusion_port: u16,
    /// Port of the preprocessing service.
    #[arg(long, env = "CAPSULE_PREPROCESS_PORT", default_value_t = 50052)]
    preprocess_port: u16,
    /// Port of the magnetic localization service.
    #[arg(long, env = "CAPSULE_MAGLOC_PORT", default_value_t = 50053)]
    magloc_port: u16,
    /// Port of the trainer service.
    #[arg(long, env = "CAPSULE_TRAINER_PORT", default_value_t = 50054)]
    trainer_port: u16,
    /// Registry the trainer publishes into (default: the models directory; fusion sees new
    /// bundles when it restarts).
    #[arg(long, env = "CAPSULE_TRAINER_REGISTRY")]
    trainer_registry: Option<PathBuf>,
    /// Directory the trainer's data sets must lie under.
    #[arg(long, env = "CAPSULE_TRAINER_DATA_ROOT", default_value = ".")]
    trainer_data_root: PathBuf,
    /// Model registry directory (one bundle directory per version).
    #[arg(long, env = "CAPSULE_MODELS_DIR", default_value = "models")]
    models_dir: PathBuf,
    /// Where fusion writes the sessions clients ask to record.
    #[arg(long, env = "CAPSULE_DATA_DIR", default_value = "recordings")]
    data_dir: PathBuf,
    /// Concurrent fusion sessions; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "CAPSULE_MAX_SESSIONS", default_value_t = capsule_fusion_service::config::DEFAULT_MAX_SESSIONS)]
    max_sessions: usize,
    /// Fusion answers every frame (non-keyframes with the latest pose), not only keyframes.
    #[arg(long, env = "CAPSULE_ESTIMATE_EVERY_FRAME")]
    estimate_every_frame: bool,
    /// Serve Prometheus metrics for every service, each on a free loopback port (printed;
    /// metrics have no authentication, so they never bind another interface here).
    #[arg(long)]
    metrics: bool,
    /// Token file (`capsule token new` prints its lines): every call but health then needs a
    /// bearer token with the method's scope, on every service.
    #[arg(long, env = "CAPSULE_AUTH_TOKENS")]
    auth_tokens: Option<PathBuf>,
    /// PEM file of an identity provider's public key(s): bearer tokens shaped like a JWT are
    /// verified against them on every service (with or without --auth-tokens).
    #[arg(long, env = "CAPSULE_AUTH_JWT_KEY", group = "jwt_keys")]
    auth_jwt_key: Option<PathBuf>,
    /// URL of an identity provider's JSON Web Key Set (https, or http to loopback): bearer
    /// tokens shaped like a JWT are verified against its keys (by `kid`) on every service,
    /// fetched at start and every reload interval (instead of --auth-jwt-key).
    #[arg(long, env = "CAPSULE_AUTH_JWKS_URL", group = "jwt_keys")]
    auth_jwks_url: Option<String>,
    /// CA certificate(s) (PEM) of the JWKS server's certificate (default: the system's).
    #[arg(long, env = "CAPSULE_AUTH_JWKS_CA", requires = "auth_jwks_url")]
    auth_jwks_ca: Option<PathBuf>,
    /// The `iss` every JWT must carry.
    #[arg(long, env = "CAPSULE_AUTH_JWT_ISSUER", requires = "jwt_keys")]
    auth_jwt_issuer: Option<String>,
    /// An audience (`aud`) every JWT must list.
    #[arg(long, env = "CAPSULE_AUTH_JWT_AUDIENCE", requires = "jwt_keys")]
    auth_jwt_audience: Option<String>,
    /// Directory with `ca.pem`, `server.pem`, `server.key` (`capsule certs --out DIR`): every
    /// service speaks TLS; preprocess and magloc require fusion's client certificate (mutual
    /// TLS). Clients then connect with `https://` and `--ca DIR/ca.pem`.
    #[arg(long, env = "CAPSULE_TLS_DIR")]
    tls_dir: Option<PathBuf>,
    /// Serve plaintext on a --host other than loopback (behind a TLS-terminating proxy only).
    #[arg(long, env = "CAPSULE_INSECURE")]
    insecure: bool,
    /// Fusion's live view for the Foxglove app on this address (`ws://HOST:PORT`, Foxglove
    /// WebSocket; port 0: a free one): every running session's camera, estimated pose and
    /// magnetic fits. The protocol has no authentication: an address other than loopback needs
    /// --insecure; reach it through an authenticated proxy or port-forward. Unset: off.
    #[arg(long, env = "CAPSULE_FOXGLOVE_ADDR")]
    foxglove_addr: Option<SocketAddr>,
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

async fn serve_one(name: &str, handle: ServerHandle) -> anyhow::Result<()> {
    println!("{name} listening on {}", url_of(handle.local_addr()));
    if let Some(m) = handle.metrics_addr() {
        println!("metrics on http://{m}/metrics");
    }
    handle.wait().await.with_context(|| format!("the {name} service failed"))
}

pub fn run(args: ServeArgs, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
    init_tracing();
    let command = match args.service {
        Some(c) => c,
        None => ServeCommand::All(AllArgs::try_parse_from(["capsule serve all"])?),
    };
    runtime.block_on(async move {
        match command {
            ServeCommand::All(all) => serve_all(all).await,
            ServeCommand::Preprocess(config) => {
                serve_one(
                    "preprocess",
                    capsule_preprocess_service::serve(config, capsule_service::termination()).await?,
                )
                .await
            }
            ServeCommand::Magloc(config) => {
                serve_one("magloc", capsule_magloc_service::serve(config, capsule_service::termination()).await?).await
            }
            ServeCommand::Fusion(config) => {
                serve_one("fusion", capsule_fusion_service::serve(*config, capsule_service::termination()).await?).await
            }
            ServeCommand::Trainer(config) => {
                serve_one("trainer", capsule_trainer_service::serve(config, capsule_service::termination()).await?)
                    .await
            }
        }
    })
}

async fn serve_all(args: AllArgs) -> anyhow::Result<()> {
    let config = ClusterConfig {
        host: args.host,
        preprocess_port: args.preprocess_port,
        magloc_port: args.magloc_port,
        fusion_port: args.fusion_port,
        models_dir: args.models_dir.clone(),
        data_dir: args.data_dir.clone(),
        max_sessions: args.max_sessions,
        metrics: args.metrics,
        shutdown_grace_ms: capsule_service::DEFAULT_SHUTDOWN_GRACE_MS,
        estimate_every_frame: args.estimate_every_frame,
        auth_tokens: args.auth_tokens.clone(),
        auth_jwt: (args.auth_jwt_key.is_some() || args.auth_jwks_url.is_some()).then(|| capsule_cluster::JwtSettings {
            public_keys: args.auth_jwt_key.clone(),
            jwks_url: args.auth_jwks_url.clone(),
            jwks_ca: args.auth_jwks_ca.clone(),
            issuer: args.auth_jwt_issuer.clone(),
            audience: args.auth_jwt_audience.clone(),
        }),
        tls_dir: args.tls_dir.clone(),
        insecure: args.insecure,
        foxglove_addr: args.foxglove_addr,
    };
    let cluster = Cluster::start(&config).await?;
    let trainer_config = capsule_trainer_service::Config {
        server: ServerArgs {
            grpc_addr: SocketAddr::new(args.host, args.trainer_port),
            metrics_addr: args.metrics.then_some(SocketAddr::from(([127, 0, 0, 1], 0))),
            auth_tokens: args.auth_tokens.clone(),
            auth_jwt_key: args.auth_jwt_key.clone(),
            auth_jwks_url: args.auth_jwks_url.clone(),
            auth_jwks_ca: args.auth_jwks_ca.clone(),
            auth_jwt_issuer: args.auth_jwt_issuer.clone(),
            auth_jwt_audience: args.auth_jwt_audience.clone(),
            tls_cert: args.tls_dir.as_ref().map(|d| d.join("server.pem")),
            tls_key: args.tls_dir.as_ref().map(|d| d.join("server.key")),
            insecure: args.insecure,
            ..ServerArgs::default()
        },
        registry: args.trainer_registry.clone().unwrap_or_else(|| args.models_dir.clone()),
        data_root: args.trainer_data_root.clone(),
        chunk_bytes: capsule_trainer_service::config::DEFAULT_CHUNK_BYTES,
        progress_buffer: capsule_trainer_service::config::DEFAULT_PROGRESS_BUFFER,
        max_concurrent_list_models: capsule_trainer_service::config::DEFAULT_MAX_CONCURRENT_LIST_MODELS,
        max_concurrent_get_model: capsule_trainer_service::config::DEFAULT_MAX_CONCURRENT_GET_MODEL,
    };
    let trainer = match capsule_trainer_service::serve(trainer_config, std::future::pending()).await {
        Ok(t) => t,
        Err(e) => {
            cluster.shutdown_and_wait().await?;
            return Err(anyhow::Error::new(e).context("the trainer service did not start"));
        }
    };
    let tls = args.tls_dir.is_some();
    let trainer_url = capsule_cluster::cluster::url_with(trainer.local_addr(), tls);
    capsule_cluster::health::wait_serving(
        capsule_cluster::client::connect_with(&trainer_url, &cluster.client_tls).await?,
        &trainer_url,
        "capsule.v1.Trainer",
        capsule_cluster::cluster::HEALTH_TIMEOUT,
    )
    .await?;
    println!("capsule cluster serving (models from {}):", args.models_dir.display());
    let rows: Vec<(&str, &ServerHandle, &str)> = vec![
        ("fusion", &cluster.fusion, "clients connect here (capsule stream --server ...)"),
        ("preprocess", &cluster.preprocess, ""),
        ("magloc", &cluster.magloc, ""),
        ("trainer", &trainer, ""),
    ];
    for (name, handle, note) in rows {
        let metrics =
            handle.metrics_addr().map(|m: SocketAddr| format!("  metrics http://{m}/metrics")).unwrap_or_default();
        println!("  {name:<11} {:<24}{metrics}  {note}", capsule_cluster::cluster::url_with(handle.local_addr(), tls));
    }
    if let Some(live) = capsule_fusion_service::live_view_addr(&cluster.fusion) {
        println!("  live view   ws://{live}  (Foxglove app: Open connection -> Foxglove WebSocket)");
    }
    println!("Ctrl-C to stop.");
    capsule_service::termination().await;
    eprintln!("stopping (open sessions get {} ms to finish)", capsule_service::DEFAULT_SHUTDOWN_GRACE_MS);
    trainer.shutdown();
    let stopped = cluster.shutdown_and_wait().await;
    trainer.wait().await.context("the trainer service failed")?;
    stopped?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::CommandFactory as _;

    use super::*;

    #[test]
    fn serve_all_takes_a_jwks_url_or_a_key_file_not_both() {
        AllArgs::command().debug_assert();
        let args = AllArgs::try_parse_from(["all", "--auth-jwks-url", "https://idp/certs", "--auth-jwt-issuer", "idp"])
            .unwrap();
        assert_eq!(args.auth_jwks_url.as_deref(), Some("https://idp/certs"));
        assert!(AllArgs::try_parse_from(["all", "--auth-jwt-key", "k.pem", "--auth-jwt-audience", "a"]).is_ok());
        assert!(
            AllArgs::try_parse_from(["all", "--auth-jwt-key", "k.pem", "--auth-jwks-url", "https://idp/c"]).is_err()
        );
        assert!(AllArgs::try_parse_from(["all", "--auth-jwt-issuer", "idp"]).is_err(), "an issuer needs keys");
    }

    #[test]
    fn serve_all_passes_the_live_view_address_to_fusion() {
        let args = AllArgs::try_parse_from(["all", "--foxglove-addr", "127.0.0.1:8765"]).unwrap();
        assert_eq!(args.foxglove_addr, Some("127.0.0.1:8765".parse().unwrap()));
        assert_eq!(AllArgs::try_parse_from(["all"]).unwrap().foxglove_addr, None);
    }
}
