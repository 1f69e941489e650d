//! Credentials and certificates change while the server runs: rotated TLS certificates, a
//! token revoked in the token file, a JWT key rotated at the identity provider.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

mod common;

use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerArgs, ServerHandle};
use common::list_services;
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-reload-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Replaces `path` the way a Secret volume or an operator's `mv` does: whole, at once.
fn replace(path: &Path, text: &str) {
    let tmp = path.with_extension("new");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

async fn start(args: ServerArgs) -> ServerHandle {
    GrpcServer::new(args, Registry::new("test")).start(std::future::pending()).await.unwrap()
}

fn fast_reload(args: ServerArgs) -> ServerArgs {
    ServerArgs { reload_interval_ms: 25, ..args }
}

/// Polls `ok` until it holds (the watcher runs every 25 ms), for at most 10 s.
async fn eventually<F, Fut>(mut ok: F) -> bool
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    for _ in 0..400 {
        if ok().await {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    false
}

async fn health_over_tls(addr: std::net::SocketAddr, ca_pem: &str) -> Result<(), String> {
    let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca_pem)).domain_name("localhost");
    let channel = Channel::from_shared(format!("https://{addr}"))
        .unwrap()
        .tls_config(tls)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("{e:?}"))?;
    HealthClient::new(channel)
        .check(HealthCheckRequest { service: String::new() })
        .await
        .map(|_| ())
        .map_err(|e| e.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rotated_certificate_is_served_without_a_restart_and_a_broken_one_is_not() {
    let dir = temp_dir("tls");
    let hosts = ["localhost".to_string(), "127.0.0.1".to_string()];
    let old = capsule_service::tls::dev_pki(&hosts, "client").unwrap();
    let new = capsule_service::tls::dev_pki(&hosts, "client").unwrap();
    let (cert, key) = (dir.join("server.pem"), dir.join("server.key"));
    std::fs::write(&cert, &old.server_pem).unwrap();
    std::fs::write(&key, &old.server_key_pem).unwrap();
    let args = ServerArgs {
        tls_cert: Some(cert.clone()),
        tls_key: Some(key.clone()),
        ..fast_reload(ServerArgs::loopback_any_port(false))
    };
    let server = start(args).await;
    let addr = server.local_addr();
    health_over_tls(addr, &old.ca_pem).await.unwrap();
    assert!(health_over_tls(addr, &new.ca_pem).await.is_err(), "the new CA cannot vouch for the old certificate");

    // Half a rotation (the new certificate, the old key): refused, the old pair stays in force.
    replace(&cert, &new.server_pem);
    tokio::time::sleep(Duration::from_millis(200)).await;
    health_over_tls(addr, &old.ca_pem).await.unwrap();
    // The rotation completed: new connections get the new certificate.
    replace(&key, &new.server_key_pem);
    assert!(eventually(|| async { health_over_tls(addr, &new.ca_pem).await.is_ok() }).await, "not reloaded");
    assert!(health_over_tls(addr, &old.ca_pem).await.is_err(), "the old certificate is still served");

    // A peer that connects and never completes its handshake holds no listener: others connect.
    let _silent = tokio::net::TcpStream::connect(addr).await.unwrap();
    health_over_tls(addr, &new.ca_pem).await.unwrap();
    server.shutdown_and_wait().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_revoked_in_the_file_is_refused_from_the_next_call_on() {
    use capsule_service::auth::token_hash_line;
    let dir = temp_dir("tokens");
    let file = dir.join("tokens");
    let both = format!("ward read {}\nops admin {}\n", token_hash_line("t-ward"), token_hash_line("t-ops"));
    std::fs::write(&file, &both).unwrap();
    let args = ServerArgs { auth_tokens: Some(file.clone()), ..fast_reload(ServerArgs::loopback_any_port(false)) };
    let server = start(args).await;
    let addr = server.local_addr();
    list_services(addr, "t-ward").await.unwrap();
    // A typo while editing: the file no longer parses, the previous tokens stay in force.
    replace(&file, &format!("{both}ward read not-a-hash\n"));
    tokio::time::sleep(Duration::from_millis(200)).await;
    list_services(addr, "t-ward").await.unwrap();
    // The ward's token revoked.
    replace(&file, &format!("ops admin {}\n", token_hash_line("t-ops")));
    let refused = eventually(|| async {
        matches!(list_services(addr, "t-ward").await, Err(s) if s.code() == Code::Unauthenticated)
    })
    .await;
    assert!(refused, "the revoked token is still accepted");
    list_services(addr, "t-ops").await.unwrap();
    server.shutdown_and_wait().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jwts_of_the_identity_provider_are_verified_and_its_key_rotation_followed() {
    use jsonwebtoken::{Algorithm, EncodingKey, Header, encode};
    let dir = temp_dir("jwt");
    let keys = dir.join("idp.pem");
    let old = rcgen::KeyPair::generate().unwrap();
    let new = rcgen::KeyPair::generate().unwrap();
    std::fs::write(&keys, old.public_key_pem()).unwrap();
    let args = ServerArgs {
        auth_jwt_key: Some(keys.clone()),
        auth_jwt_issuer: Some("https://idp.hospital.example".into()),
        auth_jwt_audience: Some("capsule".into()),
        ..fast_reload(ServerArgs::loopback_any_port(false))
    };
    let server = start(args).await;
    let addr = server.local_addr();
    let sign = |pair: &rcgen::KeyPair, scope: &str| {
        let claims = serde_json::json!({
            "sub": "dashboard-7", "iss": "https://idp.hospital.example", "aud": "capsule",
            "exp": jsonwebtoken::get_current_timestamp() + 600, "scope": scope,
        });
        let key = EncodingKey::from_ec_pem(pair.serialize_pem().as_bytes()).unwrap();
        encode(&Header::new(Algorithm::ES256), &claims, &key).unwrap()
    };
    list_services(addr, &sign(&old, "openid capsule:read")).await.unwrap();
    let e = list_services(addr, &sign(&old, "stream")).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("dashboard-7") && e.message().contains("`read`"), "{}", e.message());
    let e = list_services(addr, &sign(&new, "read")).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(e.message().contains("none of the configured public keys"), "{}", e.message());
    let e = list_services(addr, "not-a-jwt").await.unwrap_err();
    assert!(e.message().contains("only JWTs"), "{}", e.message());
    // The provider publishes its new key beside the old one, then retires the old one.
    replace(&keys, &format!("{}{}", old.public_key_pem(), new.public_key_pem()));
    assert!(eventually(|| async { list_services(addr, &sign(&new, "read")).await.is_ok() }).await);
    list_services(addr, &sign(&old, "read")).await.unwrap();
    replace(&keys, &new.public_key_pem());
    assert!(eventually(|| async { list_services(addr, &sign(&old, "read")).await.is_err() }).await);
    list_services(addr, &sign(&new, "read")).await.unwrap();
    // Health stays open without any token.
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    HealthClient::new(channel).check(HealthCheckRequest { service: String::new() }).await.unwrap();
    server.shutdown_and_wait().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}
