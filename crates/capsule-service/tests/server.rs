//! The shared server on loopback: port 0, health, reflection, metrics, shutdown.
#![allow(clippy::unwrap_used)]

use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerArgs};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_health_reflection_and_metrics_then_stops() {
    let registry = Registry::new("test");
    registry.counter("things_total", "Things.").add(3);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let handle = GrpcServer::new(ServerArgs::loopback_any_port(true), registry)
        .start(async {
            let _ = stop_rx.await;
        })
        .await
        .unwrap();
    assert_ne!(handle.local_addr().port(), 0);
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();

    let mut health = HealthClient::new(channel.clone());
    let status = health.check(HealthCheckRequest { service: String::new() }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);

    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = ServerReflectionClient::new(channel.clone())
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = replies.message().await.unwrap().unwrap().message_response
    else {
        panic!("no service list");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for wanted in ["capsule.v1.MagneticLocalizer", "capsule.v1.Preprocess", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == wanted), "{wanted} missing from {names:?}");
    }

    // The same list through the older v1alpha protocol (older grpcurl builds, Postman, Python
    // clients built on grpcio-reflection's v1alpha stubs).
    let names = list_services_v1alpha(channel.clone()).await;
    for wanted in ["capsule.v1.MagneticLocalizer", "capsule.v1.Preprocess", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == wanted), "{wanted} missing from v1alpha's {names:?}");
    }

    let mut tcp = tokio::net::TcpStream::connect(handle.metrics_addr().unwrap()).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(text.contains("test_things_total 3"), "{text}");

    // The caller's shutdown future stops the server; handlers' signal fires.
    let signal = handle.shutdown_signal();
    stop_tx.send(()).unwrap();
    handle.wait().await.unwrap();
    assert!(signal.is_triggered());
}

async fn list_services_v1alpha(channel: Channel) -> Vec<String> {
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = replies.message().await.unwrap().unwrap().message_response
    else {
        panic!("no service list over v1alpha");
    };
    list.service.into_iter().map(|s| s.name).collect()
}
