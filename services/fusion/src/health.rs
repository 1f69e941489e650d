//! The service's own health follows its downstream services': every `downstream_health_ms`
//! each replica of the preprocessing and magnetic localization services (see
//! [`crate::balance`]) is asked for its `grpc.health.v1` status. A replica that does not answer
//! SERVING within the interval is avoided by new sessions until it does again; while a service
//! has no replica answering SERVING, this service reports NOT_SERVING (overall and
//! `capsule.v1.Fusion`), so that a load balancer or an orchestrator's readiness probe stops
//! sending it sessions it would end with UNAVAILABLE. Sessions already open are not touched
//! (their streams report a loss themselves, and move to another replica).

use std::sync::Arc;
use std::time::Duration;

use capsule_service::Shutdown;
use tokio::task::JoinSet;
use tonic_health::ServingStatus;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus as WireStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::server::HealthReporter;

use crate::balance::{Pool, Replica};

/// One downstream service to check.
#[derive(Debug, Clone)]
pub struct Checked {
    /// Its replicas.
    pub pool: Arc<Pool>,
    /// Its gRPC service name (`capsule.v1.Preprocess`).
    pub service: &'static str,
}

/// `None` if `replica` answers SERVING within `timeout`, else why not.
async fn problem(pool: &Pool, replica: &Replica, service: &'static str, timeout: Duration) -> Option<String> {
    let name = format!("{} at {}", pool.what, replica.url);
    let channel = match pool.channel_of(replica) {
        Ok(c) => c,
        Err(e) => return Some(format!("{name}: {e}")),
    };
    let mut client = HealthClient::new(channel);
    let request = HealthCheckRequest { service: service.to_string() };
    match tokio::time::timeout(timeout, client.check(request)).await {
        Err(_) => Some(format!("{name} did not answer a health check within {} ms", timeout.as_millis())),
        Ok(Err(status)) => Some(format!("{name} is unreachable: {}", status.message())),
        Ok(Ok(r)) if r.get_ref().status == WireStatus::Serving as i32 => None,
        Ok(Ok(r)) => Some(format!("{name} reports {:?}", r.get_ref().status())),
    }
}

/// Checks every replica of `target` at once; `None` when at least one answers SERVING, else
/// what each said. Each replica's verdict is recorded on it.
async fn check(target: &Checked, timeout: Duration) -> Option<String> {
    let replicas = target.pool.replicas();
    if replicas.is_empty() {
        return Some(format!("no replica of {} is known ({})", target.pool.what, target.pool.spec));
    }
    let mut checks = JoinSet::new();
    for r in replicas {
        let (pool, service) = (target.pool.clone(), target.service);
        checks.spawn(async move {
            let found = problem(&pool, &r, service, timeout).await;
            let serving = found.is_none();
            if serving != r.is_healthy() {
                if serving {
                    tracing::info!(endpoint = %r.url, service = pool.service, "downstream replica is back: SERVING");
                } else if let Some(p) = &found {
                    tracing::warn!(endpoint = %r.url, service = pool.service, problem = %p, "downstream replica is down: new sessions avoid it");
                }
            }
            r.set_healthy(serving);
            found
        });
    }
    let mut problems = Vec::new();
    let mut any_serving = false;
    while let Some(done) = checks.join_next().await {
        match done {
            Ok(None) => any_serving = true,
            Ok(Some(p)) => problems.push(p),
            Err(e) => problems.push(format!("a health check of {} failed: {e}", target.pool.what)),
        }
    }
    (!any_serving).then(|| problems.join("; "))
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
            if let Some(p) = check(t, interval).await {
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
            tracing::warn!(problems = %problems.join("; "), "a downstream service has no replica up: NOT_SERVING");
        }
    }
}
