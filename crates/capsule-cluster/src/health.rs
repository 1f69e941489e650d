//! Waiting for a service to be SERVING, over the standard gRPC health protocol: the `Watch`
//! stream reports every change, so nothing polls or sleeps.

use std::time::Duration;

use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

use crate::ClusterError;

/// Waits until `service` (its full name, e.g. `capsule.v1.Fusion`; `""` for the server) on
/// `channel` reports SERVING, for at most `timeout`.
pub async fn wait_serving(channel: Channel, url: &str, service: &str, timeout: Duration) -> Result<(), ClusterError> {
    let not_serving =
        |detail: String| ClusterError::NotServing { service: service.to_string(), url: url.to_string(), detail };
    let watch = async {
        let mut health = HealthClient::new(channel);
        let mut updates = health
            .watch(HealthCheckRequest { service: service.to_string() })
            .await
            .map_err(|s| not_serving(format!("health check failed: {}", s.message())))?
            .into_inner();
        loop {
            match updates.message().await {
                Ok(Some(r)) if r.status == ServingStatus::Serving as i32 => return Ok(()),
                Ok(Some(_)) => continue,
                Ok(None) => return Err(not_serving("the health stream ended".into())),
                Err(s) => return Err(not_serving(format!("health check failed: {}", s.message()))),
            }
        }
    };
    match tokio::time::timeout(timeout, watch).await {
        Ok(r) => r,
        Err(_) => Err(not_serving(format!("not SERVING after {} s", timeout.as_secs_f64()))),
    }
}
