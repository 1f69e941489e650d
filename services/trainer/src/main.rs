//! `capsule-trainer`: the training and model-registry service. Configuration from flags or the
//! environment (`capsule-trainer --help`).

use clap::Parser;
use tracing_subscriber::EnvFilter;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    let config = capsule_trainer_service::Config::parse();
    let handle = capsule_trainer_service::serve(config, capsule_service::termination()).await?;
    handle.wait().await?;
    Ok(())
}
