//! The service's own health follows its downstream services: every
//! `downstream_health_ms` the preprocessing and magnetic localization services are asked for
//! their `grpc.health.v1` status; while either does not answer SERVING within the interval,
//! this service reports NOT_SERVING (overall and `capsule.v1.Fusion`), so that a load balancer
//! or an orchestrator's readiness probe stops sending it sessions it would end with
//! UNAVAILABLE. Sessions already open are not touched (their streams report the loss
//! themselves).

use std::time::Duration;

use capsule_service::Shutdown;
use tonic::transport::Channel;
use tonic_health::ServingStatus;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus as WireStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::server::HealthReporter;

/// One downstream service to check.
#[derive(Clone)]
pub struct Checked {
    /// The channel in force (rebuilt when fusion's client TLS identity is reloaded).
    pub channel: std::sync::Arc<dyn Fn() -> Channel + Send + Sync>,
    /// Its gRPC service name (`capsule.v1.Preprocess`).
    pub service: &'static str,
    /// "the preprocessing service at URL", for logs.
    pub name: String,
}

impl std::fmt::Debug for Checked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checked").field("service", &self.service).field("name", &self.name).finish_non_exhaustive()
    }
}

/// `None` if `target` answers SERVING within `timeout`, else why not.
async fn problem(target: &Checked, timeout: Duration) -> Option<String> {
    let mut client = HealthClient::new((target.channel)());
    let request = HealthCheckRequest { service: target.service.to_string() };
    match tokio::time::timeout(timeout, client.check(request)).await {
        Err(_) => Some(format!("{} did not answer a health check within {} ms", target.name, timeout.as_millis())),
        Ok(Err(status)) => Some(format!("{} is unreachable: {}", target.name, status.message())),
        Ok(Ok(r)) if r.get_ref().status == WireStatus::Serving as i32 => None,
        Ok(Ok(r)) => Some(format!("{} reports {:?}", target.name, r.get_ref().status())),
    }
}

/// Checks `targets` every `interval` (the first check after one interval, so a freshly started
/// server reports SERVING until then) and sets this server's status from the result, until
/// `shutdown` fires (after which the server's own NOT_SERVING stands).
pub async fn follow_downstream(
    targets: Vec<Checked>,
    interval: Duration,
    reporter: HealthReporter,
    shutdown: Shutdown,
) {
    let mut serving = true;
    loop {
        tokio::select! {
            _ = shutdown.wait() => return,
            _ = tokio::time::sleep(interval) => {}
        }
        let mut problems = Vec::new();
        for t in &targets {
            if let Some(p) = problem(t, interval).await {
                problems.push(p);
            }
        }
        let now = problems.is_empty();
        if now == serving {
            continue;
        }
        // The shutdown may have fired during the checks: never turn SERVING after it.
        if shutdown.is_triggered() {
            return;
        }
        serving = now;
        let status = if serving { ServingStatus::Serving } else { ServingStatus::NotServing };
        reporter.set_service_status("", status).await;
        reporter.set_service_status(capsule_proto::v1::fusion_server::SERVICE_NAME, status).await;
        if serving {
            tracing::info!("downstream services are back: SERVING");
        } else {
            tracing::warn!(problems = %problems.join("; "), "a downstream service is down: NOT_SERVING");
        }
    }
}
