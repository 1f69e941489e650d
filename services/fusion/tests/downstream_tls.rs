//! Fusion's client identity towards preprocess and magloc (mutual TLS) follows its files while
//! fusion runs: a completed rotation is used for the next downstream connection, a half-finished
//! one (a certificate without its key) or an unreadable file keeps the previous identity.
//!
//! The downstream services are restarted on the same ports between steps: that closes fusion's
//! open connections, so each step's session needs a new TLS handshake with the identity fusion
//! holds at that moment (an open connection keeps the session it was made with).
#![allow(clippy::unwrap_used)]

mod common;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use capsule_fusion_service::Config;
use capsule_fusion_service::config::DownstreamTlsArgs;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_service::ServerHandle;
use capsule_service::tls::dev_pki;
use common::*;
use tonic::Code;
use tonic::transport::Channel;

/// Replaces `path` whole, at once (as a Secret volume or an operator's `mv` does).
fn replace(path: &Path, text: &str) {
    let tmp = path.with_extension("new");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// Preprocess and magloc over mutual TLS: their certificate from `dir/server.*`, client
/// certificates checked against `dir/client-ca.pem`; on `addrs` (port 0 the first time).
async fn start_downstream(dir: &Path, addrs: (SocketAddr, SocketAddr)) -> (ServerHandle, ServerHandle) {
    let tls = |mut server: capsule_service::ServerArgs, addr: SocketAddr| {
        server.grpc_addr = addr;
        server.tls_cert = Some(dir.join("server.pem"));
        server.tls_key = Some(dir.join("server.key"));
        server.tls_client_ca = Some(dir.join("client-ca.pem"));
        server.metrics_addr = None;
        server.shutdown_grace_ms = 500;
        server
    };
    let mut pre = capsule_preprocess_service::Config::for_tests();
    pre.pipeline.keyframe_threshold_px = 8.0;
    pre.server = tls(pre.server, addrs.0);
    let mut mag = capsule_magloc_service::Config::for_tests();
    mag.server = tls(mag.server, addrs.1);
    let pre = capsule_preprocess_service::serve(pre, std::future::pending()).await.unwrap();
    let mag = capsule_magloc_service::serve(mag, std::future::pending()).await.unwrap();
    (pre, mag)
}

async fn restart_downstream(dir: &Path, running: (ServerHandle, ServerHandle)) -> (ServerHandle, ServerHandle) {
    let addrs = (running.0.local_addr(), running.1.local_addr());
    running.0.shutdown_and_wait().await.unwrap();
    running.1.shutdown_and_wait().await.unwrap();
    start_downstream(dir, addrs).await
}

/// A short session with a sensor layout (so both downstream streams open); its status.
async fn session(client: &mut FusionClient<Channel>, id: &str) -> Result<(), tonic::Status> {
    let s = Synthetic::default();
    let mut messages = vec![start_input(s.start(id))];
    messages.extend(s.inputs(8));
    messages.push(end_input());
    let mut stream = client.localize(tokio_stream::iter(messages)).await?.into_inner();
    let estimates = collect(&mut stream).await.map_err(|(status, _)| status)?;
    assert!(!estimates.is_empty() && estimates.iter().all(|e| e.error.is_none()), "{estimates:?}");
    Ok(())
}

/// A session succeeds within 10 s (the first one after a downstream restart may still meet the
/// connection that restart closed).
async fn eventually_a_session(client: &mut FusionClient<Channel>, id: &str) -> Result<(), tonic::Status> {
    let mut last = Ok(());
    for _ in 0..100 {
        last = session(client, id).await;
        if last.is_ok() {
            return last;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    last
}

fn fusion_config(dir: &Path, downstream: &(ServerHandle, ServerHandle)) -> Config {
    let mut config = Config::for_tests(
        format!("https://{}", downstream.0.local_addr()),
        format!("https://{}", downstream.1.local_addr()),
        registry().0.clone(),
    );
    config.data_dir = scratch("tls-data");
    config.downstream_health_ms = 0;
    config.server.reload_interval_ms = 25;
    config.downstream_tls = DownstreamTlsArgs {
        ca: Some(dir.join("ca.pem")),
        cert: Some(dir.join("fusion.pem")),
        key: Some(dir.join("fusion.key")),
    };
    config
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rotated_client_certificate_is_used_downstream_without_a_restart_and_half_rotations_are_not() {
    let dir: PathBuf = scratch("tls");
    let hosts = ["localhost".to_string(), "127.0.0.1".to_string()];
    // The downstream services keep their server certificate from `old`; fusion's client
    // certificate moves from `old`'s CA to `new`'s.
    let old = dev_pki(&hosts, "fusion").unwrap();
    let new = dev_pki(&hosts, "fusion").unwrap();
    std::fs::write(dir.join("ca.pem"), &old.ca_pem).unwrap();
    std::fs::write(dir.join("server.pem"), &old.server_pem).unwrap();
    std::fs::write(dir.join("server.key"), &old.server_key_pem).unwrap();
    std::fs::write(dir.join("client-ca.pem"), &old.ca_pem).unwrap();
    std::fs::write(dir.join("fusion.pem"), &old.client_pem).unwrap();
    std::fs::write(dir.join("fusion.key"), &old.client_key_pem).unwrap();

    let mut downstream = start_downstream(&dir, ("127.0.0.1:0".parse().unwrap(), "127.0.0.1:0".parse().unwrap())).await;
    let fusion =
        capsule_fusion_service::serve_with_models(fusion_config(&dir, &downstream), models(), std::future::pending())
            .await
            .unwrap();
    let mut client = FusionClient::new(wait_healthy(&fusion, "capsule.v1.Fusion").await);
    session(&mut client, "tls-1").await.unwrap();

    // Half a rotation: the new certificate is in place, its key is not. The pair does not
    // build; after the downstream restarts, fusion connects again with the old identity.
    replace(&dir.join("fusion.pem"), &new.client_pem);
    tokio::time::sleep(Duration::from_millis(200)).await;
    downstream = restart_downstream(&dir, downstream).await;
    eventually_a_session(&mut client, "tls-2").await.expect("the old identity must stay in force");

    // The downstream services now trust only the new CA: fusion's old certificate is refused
    // on its next connection.
    replace(&dir.join("client-ca.pem"), &new.ca_pem);
    downstream = restart_downstream(&dir, downstream).await;
    // (The first attempt may still meet the connection the restart closed; then the refusal
    // must hold on every new connection.)
    let _ = session(&mut client, "tls-3").await;
    for attempt in 0..3 {
        let refused = session(&mut client, "tls-3").await.expect_err("the old CA's certificate must be refused");
        assert_eq!(refused.code(), Code::Unavailable, "attempt {attempt}: {refused:?}");
    }

    // The rotation completes: the next session connects with the new identity; fusion was not
    // restarted.
    replace(&dir.join("fusion.key"), &new.client_key_pem);
    eventually_a_session(&mut client, "tls-4").await.expect("the rotated identity was not picked up");

    // An unreadable key file keeps the identity in force.
    std::fs::remove_file(dir.join("fusion.key")).unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    downstream = restart_downstream(&dir, downstream).await;
    eventually_a_session(&mut client, "tls-5").await.expect("a missing key must not replace a working identity");

    fusion.shutdown_and_wait().await.unwrap();
    downstream.0.shutdown_and_wait().await.unwrap();
    downstream.1.shutdown_and_wait().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}
