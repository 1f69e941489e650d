//! Fusion's configuration for an in-process cluster.

use capsule_service::{ServerArgs, ServerHandle, ServiceError};

use crate::ClusterConfig;

pub(crate) fn config(
    server: ServerArgs,
    preprocess_url: &str,
    magloc_url: &str,
    cluster: &ClusterConfig,
) -> capsule_fusion_service::Config {
    capsule_fusion_service::Config {
        server,
        preprocess_addr: preprocess_url.to_string(),
        magloc_addr: magloc_url.to_string(),
        models_dir: cluster.models_dir.clone(),
        data_dir: cluster.data_dir.clone(),
        max_sessions: cluster.max_sessions,
        estimate_every_frame: cluster.estimate_every_frame,
        foxglove_addr: cluster.foxglove_addr,
        downstream_tls: {
            let t = cluster.client_tls();
            capsule_fusion_service::config::DownstreamTlsArgs { ca: t.ca, cert: t.cert, key: t.key }
        },
        ..capsule_fusion_service::Config::default()
    }
}

pub(crate) async fn serve(config: capsule_fusion_service::Config) -> Result<ServerHandle, ServiceError> {
    capsule_fusion_service::serve(config, std::future::pending()).await
}
