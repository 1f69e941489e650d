//! `capsule-preprocess`: the preprocessing service. Configuration from flags or the environment
//! (`capsule-preprocess --help`).

use clap::Parser;
use tracing_subscriber::EnvFilter;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let config = capsule_preprocess_service::Config::parse();
    let handle = capsule_preprocess_service::serve(config, capsule_service::termination()).await?;
    handle.wait().await?;
    Ok(())
}
