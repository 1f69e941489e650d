//! The sessions API over HTTP/JSON (`--http-addr`): every route of `openapi.json` is served and
//! nothing else; list, get, export, events, delete and audit answer as their gRPC calls; errors
//! carry the gRPC code; bearer tokens and scopes apply as on gRPC.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::time::Duration;

use capsule_fusion_service::http::ROUTES;
use common::*;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

fn free_addr() -> SocketAddr {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap()
}

struct Reply {
    status: u16,
    content_type: String,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }
    fn text(&self) -> String {
        String::from_utf8(self.body.clone()).unwrap()
    }
}

fn request(method: &str, path: &str, token: Option<&str>) -> String {
    let auth = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    format!("{method} {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n")
}

/// One HTTP/1.1 request, `Connection: close`, the whole reply (chunked bodies joined).
async fn call(addr: SocketAddr, method: &str, path: &str, token: Option<&str>) -> Reply {
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(request(method, path, token).as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    tokio::time::timeout(Duration::from_secs(20), tcp.read_to_end(&mut raw)).await.unwrap().unwrap();
    parse(&raw)
}

fn parse(raw: &[u8]) -> Reply {
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut body = raw[split + 4..].to_vec();
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    let header = |name: &str| {
        head.lines().find_map(|l| {
            l.split_once(':').filter(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.trim().to_string())
        })
    };
    if header("transfer-encoding").is_some_and(|v| v.contains("chunked")) {
        let mut out = Vec::new();
        let mut rest = &body[..];
        loop {
            let line_end = rest.windows(2).position(|w| w == b"\r\n").unwrap();
            let size = usize::from_str_radix(std::str::from_utf8(&rest[..line_end]).unwrap().trim(), 16).unwrap();
            if size == 0 {
                break;
            }
            out.extend_from_slice(&rest[line_end + 2..line_end + 2 + size]);
            rest = &rest[line_end + 2 + size + 2..];
        }
        body = out;
    }
    Reply { status, content_type: header("content-type").unwrap_or_default(), body }
}

/// A TLS client trusting `ca_pem`, presenting `identity` (certificate, key PEM) when given.
fn tls_client(ca_pem: &str, identity: Option<(&str, &str)>) -> tokio_rustls::TlsConnector {
    use rustls::pki_types::pem::PemObject as _;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(c.unwrap()).unwrap();
    }
    let builder = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots);
    let mut config = match identity {
        Some((cert, key)) => builder
            .with_client_auth_cert(
                CertificateDer::pem_slice_iter(cert.as_bytes()).collect::<Result<Vec<_>, _>>().unwrap(),
                PrivateKeyDer::from_pem_slice(key.as_bytes()).unwrap(),
            )
            .unwrap(),
        None => builder.with_no_client_auth(),
    };
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    tokio_rustls::TlsConnector::from(std::sync::Arc::new(config))
}

/// One request over TLS to `localhost` at `addr`; the reply, or why there is none (handshake
/// refused either way, connection closed without an answer).
async fn call_tls(
    addr: SocketAddr,
    client: &tokio_rustls::TlsConnector,
    method: &str,
    path: &str,
) -> Result<Reply, String> {
    let tcp = tokio::net::TcpStream::connect(addr).await.map_err(|e| e.to_string())?;
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut tls = tokio::time::timeout(Duration::from_secs(20), client.connect(name, tcp))
        .await
        .map_err(|_| "handshake timed out".to_string())?
        .map_err(|e| format!("handshake: {e}"))?;
    assert_eq!(tls.get_ref().1.alpn_protocol(), Some(&b"http/1.1"[..]), "ALPN http/1.1");
    tls.write_all(request(method, path, None).as_bytes()).await.map_err(|e| format!("write: {e}"))?;
    let mut raw = Vec::new();
    let mut buf = [0u8; 16 * 1024];
    loop {
        match tokio::time::timeout(Duration::from_secs(20), tls.read(&mut buf)).await {
            Err(_) => return Err("read timed out".into()),
            Ok(Ok(0)) => break,
            Ok(Ok(n)) => raw.extend_from_slice(&buf[..n]),
            // A peer that closes without close_notify after a whole answer.
            Ok(Err(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof && !raw.is_empty() => break,
            Ok(Err(e)) => return Err(format!("read: {e}")),
        }
    }
    if raw.is_empty() {
        return Err("closed without an answer".into());
    }
    Ok(parse(&raw))
}

async fn run_session(chain: &mut Chain, session_id: &str, patient: &str) -> usize {
    let s = Synthetic::default();
    let mut start = s.start(session_id);
    start.patient_id = patient.into();
    let mut messages = vec![start_input(start)];
    messages.extend(s.inputs(30));
    messages.push(end_input());
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    collect(&mut stream).await.unwrap().into_iter().filter(|e| e.error.is_none()).count()
}

async fn completed_uid(addr: SocketAddr, patient: &str, token: Option<&str>) -> String {
    for _ in 0..200 {
        let r = call(addr, "GET", &format!("/v1/sessions?patient_id={patient}&status=completed"), token).await;
        assert_eq!(r.status, 200, "{}", r.text());
        if let Some(s) = r.json()["sessions"].as_array().and_then(|a| a.first().cloned()) {
            return s["uid"].as_str().unwrap().to_string();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("the session did not reach the store");
}

#[test]
fn the_openapi_document_names_exactly_the_served_routes() {
    let doc: Value = serde_json::from_str(capsule_fusion_service::http::OPENAPI).unwrap();
    assert_eq!(doc["openapi"].as_str().unwrap().split('.').next(), Some("3"));
    let mut documented = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for method in item.as_object().unwrap().keys() {
            documented.insert((method.clone(), path.clone()));
        }
    }
    let served: BTreeSet<_> = ROUTES.iter().map(|(m, p)| (m.to_string(), p.to_string())).collect();
    assert_eq!(documented, served);
    // Every $ref resolves.
    let text = capsule_fusion_service::http::OPENAPI;
    for r in text.split("\"$ref\": \"#/").skip(1) {
        let pointer = format!("/{}", &r[..r.find('"').unwrap()]);
        assert!(doc.pointer(&pointer).is_some(), "dangling $ref {pointer}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_as_its_grpc_call() {
    let addr = free_addr();
    let mut chain = start_chain(|c| {
        c.fusion.store_url = String::new();
        c.fusion.default_model = "magnetic-kalman".into();
        c.fusion.http_addr = Some(addr);
    })
    .await;
    let sent = run_session(&mut chain, "http-run", "MRN-42").await;
    let uid = completed_uid(addr, "MRN-42", None).await;

    let list = call(addr, "GET", "/v1/sessions", None).await;
    assert_eq!(list.content_type, "application/json");
    let sessions = list.json()["sessions"].as_array().unwrap().clone();
    assert_eq!(sessions.len(), 1);
    assert_eq!(sessions[0]["patient_id"], "MRN-42");
    assert_eq!(sessions[0]["status"], "completed");

    let detail = call(addr, "GET", &format!("/v1/sessions/{uid}"), None).await.json();
    assert_eq!(detail["estimates"].as_array().unwrap().len(), sent);
    assert_eq!(detail["estimates"][0]["position_m"].as_array().unwrap().len(), 3);
    // magnetic-kalman: the camera position's covariance and sigmas, no rotation block.
    let covariance = &detail["estimates"][1]["covariance"];
    assert_eq!(covariance["position"].as_array().unwrap().len(), 9, "{covariance}");
    assert_eq!(covariance["position_sigma_m"].as_array().unwrap().len(), 3, "{covariance}");
    assert!(covariance["pose"].is_null() && covariance["rotation_sigma_rad"].is_null(), "{covariance}");
    let summary = call(addr, "GET", &format!("/v1/sessions/{uid}?summary_only=true"), None).await.json();
    assert!(summary["estimates"].as_array().unwrap().is_empty());

    let tum = call(addr, "GET", &format!("/v1/sessions/{uid}/export/tum"), None).await;
    assert_eq!((tum.status, tum.content_type.as_str()), (200, "text/plain"));
    assert_eq!(tum.text().lines().count(), sent);
    let fhir = call(addr, "GET", &format!("/v1/sessions/{uid}/export/fhir"), None).await;
    assert_eq!(fhir.content_type, "application/fhir+json");
    assert_eq!(fhir.json()["resourceType"], "Bundle");

    let events = call(addr, "GET", &format!("/v1/sessions/{uid}/events"), None).await;
    assert_eq!(events.content_type, "text/event-stream");
    let text = events.text();
    assert_eq!(text.matches("event: estimate").count(), sent, "{text}");
    assert!(text.trim_end().ends_with("data: {}") && text.contains("event: end"), "{text}");

    let openapi = call(addr, "GET", "/v1/openapi.json", None).await;
    assert_eq!(openapi.json()["info"]["version"], "1");

    // Errors: JSON with the gRPC code and the matching HTTP status.
    let missing = call(addr, "GET", "/v1/sessions/0000", None).await;
    assert_eq!((missing.status, missing.json()["code"].as_str()), (404, Some("NOT_FOUND")));
    let bad = call(addr, "GET", "/v1/sessions?status=lost", None).await;
    assert_eq!(bad.status, 400);
    assert!(bad.json()["message"].as_str().unwrap().contains("running, completed"));
    let bad = call(addr, "GET", "/v1/sessions?limit=-1", None).await;
    assert_eq!(bad.status, 400);
    let bad = call(addr, "GET", &format!("/v1/sessions/{uid}/export/pdf"), None).await;
    assert_eq!(bad.status, 400);

    let deleted = call(addr, "DELETE", &format!("/v1/sessions/{uid}"), None).await;
    assert_eq!(deleted.status, 200, "{}", deleted.text());
    assert_eq!(call(addr, "GET", &format!("/v1/sessions/{uid}"), None).await.status, 404);
    let audit = call(addr, "GET", &format!("/v1/audit?uid={uid}"), None).await.json();
    let actions: Vec<&str> =
        audit["records"].as_array().unwrap().iter().map(|r| r["action"].as_str().unwrap()).collect();
    assert!(actions.starts_with(&["get", "get", "export:tum", "export:fhir", "watch"]), "{actions:?}");
    assert!(actions.contains(&"delete"));
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_and_scopes_apply_as_on_grpc_and_a_non_loopback_plaintext_address_is_refused() {
    use capsule_service::auth::token_hash_line;
    let tokens = scratch("http-auth").join("tokens");
    let lines = format!(
        "client stream {}\nward read {}\nadmin admin {}\n",
        token_hash_line("s3"),
        token_hash_line("r3"),
        token_hash_line("a3")
    );
    std::fs::write(&tokens, lines).unwrap();
    let addr = free_addr();
    let mut chain = start_chain(|c| {
        c.fusion.store_url = String::new();
        c.fusion.default_model = "magnetic-kalman".into();
        c.fusion.http_addr = Some(addr);
        c.fusion.server.auth_tokens = Some(tokens.clone());
    })
    .await;
    // The gRPC session with the streaming token.
    let s = Synthetic::default();
    let mut start = s.start("auth-run");
    start.patient_id = "MRN-7".into();
    let mut messages = vec![start_input(start)];
    messages.extend(s.inputs(20));
    messages.push(end_input());
    let mut request = tonic::Request::new(tokio_stream::iter(messages));
    request.metadata_mut().insert("authorization", "Bearer s3".parse().unwrap());
    let mut stream = chain.client.localize(request).await.unwrap().into_inner();
    collect(&mut stream).await.unwrap();

    let none = call(addr, "GET", "/v1/sessions", None).await;
    assert_eq!((none.status, none.json()["code"].as_str()), (401, Some("UNAUTHENTICATED")));
    let wrong = call(addr, "GET", "/v1/sessions", Some("s3")).await;
    assert_eq!(wrong.status, 403, "a streaming token cannot read: {}", wrong.text());
    let uid = completed_uid(addr, "MRN-7", Some("r3")).await;
    let refused = call(addr, "DELETE", &format!("/v1/sessions/{uid}"), Some("r3")).await;
    assert_eq!(refused.status, 403);
    assert!(refused.json()["message"].as_str().unwrap().contains("admin"));
    assert_eq!(call(addr, "GET", "/v1/audit", Some("r3")).await.status, 403);
    assert_eq!(call(addr, "GET", "/v1/openapi.json", None).await.status, 200, "the description is open");
    let audit = call(addr, "GET", &format!("/v1/audit?uid={uid}"), Some("a3")).await.json();
    let who: Vec<&str> = audit["records"].as_array().unwrap().iter().map(|r| r["identity"].as_str().unwrap()).collect();
    assert!(who.contains(&"admin"), "{who:?}");
    let listed = call(addr, "GET", "/v1/audit?identity=ward", Some("a3")).await.json();
    assert!(listed["records"].as_array().unwrap().iter().all(|r| r["identity"] == "ward"));
    assert!(!listed["records"].as_array().unwrap().is_empty());
    chain.stop().await;

    // Plaintext HTTP off loopback needs --insecure.
    let mut config =
        capsule_fusion_service::Config::for_tests("http://127.0.0.1:1", "http://127.0.0.1:1", registry().0.clone());
    config.store_url = String::new();
    config.data_dir = scratch("http-refused");
    config.http_addr = Some("0.0.0.0:0".parse().unwrap());
    let e = capsule_fusion_service::serve_with_models(config, models(), std::future::pending()).await.unwrap_err();
    assert!(e.to_string().contains("not a loopback address"), "{e}");
}

/// Replaces `path` whole, at once (as a Secret volume or an operator's `mv` does).
fn replace(path: &std::path::Path, text: &str) {
    let tmp = path.with_extension("new");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// With `--tls-cert/--tls-key/--tls-client-ca` the HTTP/JSON API speaks TLS with the gRPC
/// port's certificate, mutual like it: a client with a certificate of the client CA is
/// answered, one without is refused, a plaintext client gets no HTTP answer, and a rotated
/// certificate is served to the next connection (the old one no longer).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_speaks_mutual_tls_with_the_grpc_certificate_and_follows_its_rotation() {
    let dir = scratch("http-tls");
    let hosts = ["localhost".to_string(), "127.0.0.1".to_string()];
    let first = capsule_service::tls::dev_pki(&hosts, "ward-system").unwrap();
    std::fs::write(dir.join("server.pem"), &first.server_pem).unwrap();
    std::fs::write(dir.join("server.key"), &first.server_key_pem).unwrap();
    std::fs::write(dir.join("client-ca.pem"), &first.ca_pem).unwrap();
    let addr = free_addr();
    let mut config =
        capsule_fusion_service::Config::for_tests("http://127.0.0.1:1", "http://127.0.0.1:1", registry().0.clone());
    config.store_url = String::new();
    config.data_dir = scratch("http-tls-data");
    // Not loopback-only any more: TLS needs no --insecure.
    config.http_addr = Some(addr);
    config.server.insecure = false;
    config.server.tls_cert = Some(dir.join("server.pem"));
    config.server.tls_key = Some(dir.join("server.key"));
    config.server.tls_client_ca = Some(dir.join("client-ca.pem"));
    config.server.reload_interval_ms = 50;
    let fusion = capsule_fusion_service::serve_with_models(config, models(), std::future::pending()).await.unwrap();

    let with_cert = tls_client(&first.ca_pem, Some((&first.client_pem, &first.client_key_pem)));
    let reply = call_tls(addr, &with_cert, "GET", "/v1/sessions").await.unwrap();
    assert_eq!(reply.status, 200, "{}", reply.text());
    assert!(reply.json()["sessions"].as_array().unwrap().is_empty());
    let openapi = call_tls(addr, &with_cert, "GET", "/v1/openapi.json").await.unwrap();
    assert_eq!(openapi.json()["info"]["version"], "1");

    // Mutual TLS: no client certificate, no answer.
    let anonymous = tls_client(&first.ca_pem, None);
    let refused = call_tls(addr, &anonymous, "GET", "/v1/sessions").await;
    assert!(refused.is_err(), "a client without a certificate was answered: {}", refused.unwrap().status);
    // Plaintext HTTP on the TLS port: no HTTP answer (the handshake fails, the connection closes).
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(request("GET", "/v1/sessions", None).as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(20), tcp.read_to_end(&mut raw)).await.unwrap();
    assert!(!raw.starts_with(b"HTTP/"), "a plaintext client was answered: {}", String::from_utf8_lossy(&raw));

    // Rotation to a new CA, server certificate and key: the next connections get the new ones.
    let second = capsule_service::tls::dev_pki(&hosts, "ward-system").unwrap();
    replace(&dir.join("server.key"), &second.server_key_pem);
    replace(&dir.join("server.pem"), &second.server_pem);
    replace(&dir.join("client-ca.pem"), &second.ca_pem);
    let rotated = tls_client(&second.ca_pem, Some((&second.client_pem, &second.client_key_pem)));
    let mut answered = None;
    for _ in 0..400 {
        if let Ok(r) = call_tls(addr, &rotated, "GET", "/v1/sessions").await {
            answered = Some(r);
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    assert_eq!(answered.expect("the rotated certificate was never served").status, 200);
    let old = call_tls(addr, &with_cert, "GET", "/v1/sessions").await;
    assert!(old.is_err(), "the old CA's client still verified the server after the rotation");
    fusion.shutdown_and_wait().await.unwrap();
}
