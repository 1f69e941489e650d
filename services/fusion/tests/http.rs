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

/// One HTTP/1.1 request, `Connection: close`, the whole reply (chunked bodies joined).
async fn call(addr: SocketAddr, method: &str, path: &str, token: Option<&str>) -> Reply {
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    let req = format!("{method} {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n");
    tcp.write_all(req.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    tokio::time::timeout(Duration::from_secs(20), tcp.read_to_end(&mut raw)).await.unwrap().unwrap();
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
