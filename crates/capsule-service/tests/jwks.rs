//! JWT keys from the identity provider's JSON Web Key Set over HTTP(S) (`--auth-jwks-url`),
//! against a small provider started on loopback inside the test (no other address is used).
#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine as _;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
mod common;

use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerArgs, ServerHandle};
use common::list_services;
use http_body_util::Full;
use hyper::body::Bytes;
use jsonwebtoken::{Algorithm, EncodingKey, Header, encode};
use tonic::Code;

const ISSUER: &str = "https://idp.hospital.example";

/// What the provider answers, and how often it was asked.
#[derive(Default)]
struct Provider {
    answer: Mutex<(u16, Vec<u8>)>,
    hits: AtomicUsize,
}

impl Provider {
    fn set(&self, status: u16, body: impl Into<Vec<u8>>) {
        *self.answer.lock().unwrap() = (status, body.into());
    }

    fn hits(&self) -> usize {
        self.hits.load(Ordering::SeqCst)
    }

    /// Waits until the provider has been asked `more` more times (the refresh runs every 25 ms).
    async fn asked_again(&self, more: usize) -> bool {
        let want = self.hits() + more;
        for _ in 0..400 {
            if self.hits() >= want {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        false
    }
}

/// An HTTP/1 provider on 127.0.0.1 (over TLS with `tls`), answering every path alike.
async fn provider(tls: Option<rustls::ServerConfig>) -> (Arc<Provider>, SocketAddr) {
    let state = Arc::new(Provider::default());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let acceptor = tls.map(|c| tokio_rustls::TlsAcceptor::from(Arc::new(c)));
    let served = state.clone();
    tokio::spawn(async move {
        loop {
            let Ok((tcp, _)) = listener.accept().await else { return };
            let state = served.clone();
            let acceptor = acceptor.clone();
            tokio::spawn(async move {
                let service = hyper::service::service_fn(move |_request| {
                    let state = state.clone();
                    async move {
                        state.hits.fetch_add(1, Ordering::SeqCst);
                        let (status, body) = state.answer.lock().unwrap().clone();
                        let response = hyper::Response::builder()
                            .status(status)
                            .header("content-type", "application/json")
                            .body(Full::new(Bytes::from(body)))
                            .unwrap();
                        Ok::<_, std::convert::Infallible>(response)
                    }
                });
                let http = hyper::server::conn::http1::Builder::new();
                match acceptor {
                    Some(a) => {
                        if let Ok(tls) = a.accept(tcp).await {
                            let _ = http.serve_connection(hyper_util::rt::TokioIo::new(tls), service).await;
                        }
                    }
                    None => {
                        let _ = http.serve_connection(hyper_util::rt::TokioIo::new(tcp), service).await;
                    }
                }
            });
        }
    });
    (state, addr)
}

/// A signing key of the provider and its JWK.
struct SigningKey {
    kid: &'static str,
    private: EncodingKey,
    jwk: serde_json::Value,
}

fn signing_key(kid: &'static str) -> SigningKey {
    let pair = rcgen::KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256).unwrap();
    let raw = pair.public_key_raw();
    let jwk = serde_json::json!({
        "kty": "EC", "crv": "P-256", "use": "sig", "alg": "ES256", "kid": kid,
        "x": URL_SAFE_NO_PAD.encode(&raw[1..33]), "y": URL_SAFE_NO_PAD.encode(&raw[33..65]),
    });
    SigningKey { kid, private: EncodingKey::from_ec_pem(pair.serialize_pem().as_bytes()).unwrap(), jwk }
}

fn set_of(keys: &[&SigningKey]) -> Vec<u8> {
    serde_json::json!({ "keys": keys.iter().map(|k| k.jwk.clone()).collect::<Vec<_>>() }).to_string().into_bytes()
}

/// A token signed by `key`, its header naming `kid`.
fn token(key: &SigningKey, kid: &str) -> String {
    let claims = serde_json::json!({
        "sub": "dashboard-7", "iss": ISSUER, "aud": "capsule",
        "exp": jsonwebtoken::get_current_timestamp() + 600, "scope": "read",
    });
    let mut header = Header::new(Algorithm::ES256);
    header.kid = Some(kid.to_string());
    encode(&header, &claims, &key.private).unwrap()
}

fn args(url: String, reload_ms: u64) -> ServerArgs {
    ServerArgs {
        auth_jwks_url: Some(url),
        auth_jwt_issuer: Some(ISSUER.into()),
        auth_jwt_audience: Some("capsule".into()),
        reload_interval_ms: reload_ms,
        ..ServerArgs::loopback_any_port(false)
    }
}

async fn start(args: ServerArgs) -> Result<ServerHandle, String> {
    GrpcServer::new(args, Registry::new("test")).start(std::future::pending()).await.map_err(|e| e.to_string())
}

async fn eventually_ok(addr: SocketAddr, token: &str) -> bool {
    for _ in 0..400 {
        if list_services(addr, token).await.is_ok() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_of_the_set_verify_tokens_by_kid_a_rotation_is_followed_and_bad_answers_keep_the_last_good_set() {
    let (idp, idp_addr) = provider(None).await;
    let (k1, k2) = (signing_key("k1"), signing_key("k2"));
    idp.set(200, set_of(&[&k1]));
    let server = start(args(format!("http://{idp_addr}/realms/capsule/certs"), 25)).await.unwrap();
    let addr = server.local_addr();

    list_services(addr, &token(&k1, k1.kid)).await.unwrap();
    let e = list_services(addr, &token(&k1, "k-unknown")).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(e.message().contains("(`kid`) \"k-unknown\" is not in") && e.message().contains("kids: \"k1\""), "{e:?}");
    let e = list_services(addr, &token(&k2, k1.kid)).await.unwrap_err();
    assert!(e.message().contains("matches none"), "a key named k1 but another signature: {e:?}");

    // The provider publishes its next key beside the current one, then retires the old one.
    idp.set(200, set_of(&[&k1, &k2]));
    assert!(eventually_ok(addr, &token(&k2, k2.kid)).await, "the new key was not fetched");
    list_services(addr, &token(&k1, k1.kid)).await.unwrap();
    idp.set(200, set_of(&[&k2]));
    let mut retired = false;
    for _ in 0..400 {
        if list_services(addr, &token(&k1, k1.kid)).await.is_err() {
            retired = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    assert!(retired, "the retired key is still accepted");

    // An error, junk, a set without a usable key, an oversize answer (which would bring k1
    // back): each fetch fails and the last good set (k2 only) stays in force.
    let mut oversize = serde_json::json!({"keys": [k1.jwk.clone(), k2.jwk.clone()]});
    oversize["padding"] = serde_json::json!("x".repeat(capsule_service::jwks::MAX_JWKS_BYTES));
    for (status, body) in [
        (500, b"internal error".to_vec()),
        (200, b"<html>maintenance</html>".to_vec()),
        (200, br#"{"keys": [{"kty": "oct", "kid": "k1", "k": "c2VjcmV0"}]}"#.to_vec()),
        (200, oversize.to_string().into_bytes()),
    ] {
        idp.set(status, body);
        assert!(
            idp.asked_again(3).await,
            "answer {status}: the key set was not fetched again ({} fetches)",
            idp.hits()
        );
        list_services(addr, &token(&k2, k2.kid)).await.unwrap();
        let e = list_services(addr, &token(&k1, k1.kid)).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "answer {status}: {e:?}");
    }
    server.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_kid_asks_for_one_early_fetch_per_minimum_interval() {
    let (idp, idp_addr) = provider(None).await;
    let (k1, k2) = (signing_key("k1"), signing_key("k2"));
    idp.set(200, set_of(&[&k1]));
    // No regular refresh: only tokens naming an unknown kid make the set be fetched again.
    let min_refetch = Duration::from_millis(300);
    let args = ServerArgs {
        auth_jwks_min_refetch_ms: min_refetch.as_millis() as u64,
        ..args(format!("http://{idp_addr}/jwks"), 0)
    };
    let server = start(args).await.unwrap();
    let addr = server.local_addr();
    assert_eq!(idp.hits(), 1, "fetched once at start");
    list_services(addr, &token(&k1, k1.kid)).await.unwrap();

    // The provider rotates: the first token of the new key is refused, and asks for a fetch.
    idp.set(200, set_of(&[&k1, &k2]));
    let e = list_services(addr, &token(&k2, k2.kid)).await.unwrap_err();
    assert!(e.message().contains("retry shortly"), "{e:?}");
    assert!(eventually_ok(addr, &token(&k2, k2.kid)).await, "the unknown kid did not bring a fetch");

    // A stranger's flood of made-up kids: at most one fetch per minimum interval.
    let (before, started) = (idp.hits(), Instant::now());
    let mut sent = 0;
    while started.elapsed() < Duration::from_millis(1000) {
        let kid = format!("forged-{sent}");
        assert!(list_services(addr, &token(&k1, &kid)).await.is_err());
        sent += 1;
    }
    tokio::time::sleep(min_refetch).await;
    let fetches = idp.hits() - before;
    let allowed = (started.elapsed().as_millis() / min_refetch.as_millis()) as usize + 1;
    assert!(sent > 20 && fetches >= 1 && fetches <= allowed, "{sent} tokens, {fetches} fetches (at most {allowed})");
    server.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_does_not_start_without_its_key_set() {
    let (idp, idp_addr) = provider(None).await;
    let url = format!("http://{idp_addr}/jwks");
    let k1 = signing_key("k1");
    let mut oversize = serde_json::json!({"keys": [k1.jwk.clone()]});
    oversize["padding"] = serde_json::json!("x".repeat(capsule_service::jwks::MAX_JWKS_BYTES));
    for (status, body, says) in [
        (503, b"down".to_vec(), "answered HTTP 503".to_string()),
        (302, Vec::new(), "redirects are not followed".to_string()),
        (200, b"not json".to_vec(), "did not answer a JSON Web Key Set".to_string()),
        (200, br#"{"keys": []}"#.to_vec(), "no usable signing key".to_string()),
        (200, oversize.to_string().into_bytes(), format!("more than {} bytes", capsule_service::jwks::MAX_JWKS_BYTES)),
    ] {
        idp.set(status, body);
        let e = start(args(url.clone(), 25)).await.unwrap_err();
        assert!(e.contains("--auth-jwks-url") && e.contains(&url) && e.contains(&says), "{says}: {e}");
    }
    // Nothing listens there.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let e = start(args(format!("http://{closed}/jwks"), 25)).await.unwrap_err();
    assert!(e.contains("cannot reach"), "{e}");
    // Plain http to another host is refused before any traffic.
    let e = start(args("http://idp.example.invalid/jwks".into(), 25)).await.unwrap_err();
    assert!(e.contains("over plain http") && e.contains("--insecure"), "{e}");
    let both = ServerArgs { auth_jwt_key: Some("idp.pem".into()), ..args(url, 25) };
    assert!(start(both).await.unwrap_err().contains("give one of them"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_set_is_fetched_over_https_from_a_server_the_given_ca_vouches_for() {
    let dir = std::env::temp_dir().join(format!("capsule-jwks-tls-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = capsule_service::tls::dev_pki(&["localhost".into(), "127.0.0.1".into()], "x").unwrap();
    let other = capsule_service::tls::dev_pki(&["localhost".into()], "x").unwrap();
    pki.write(&dir).unwrap();
    std::fs::write(dir.join("other-ca.pem"), &other.ca_pem).unwrap();
    let files = capsule_service::tls::ServerTlsFiles {
        cert: dir.join("server.pem"),
        key: dir.join("server.key"),
        client_ca: None,
    };
    let mut tls = files.build().unwrap();
    tls.alpn_protocols = vec![b"http/1.1".to_vec()];
    let (idp, idp_addr) = provider(Some(tls)).await;
    let k1 = signing_key("k1");
    idp.set(200, set_of(&[&k1]));
    let url = format!("https://localhost:{}/jwks", idp_addr.port());

    let trusted = ServerArgs { auth_jwks_ca: Some(dir.join("ca.pem")), ..args(url.clone(), 25) };
    let server = start(trusted).await.unwrap();
    list_services(server.local_addr(), &token(&k1, k1.kid)).await.unwrap();
    server.shutdown_and_wait().await.unwrap();

    let untrusted = ServerArgs { auth_jwks_ca: Some(dir.join("other-ca.pem")), ..args(url, 25) };
    let e = start(untrusted).await.unwrap_err();
    assert!(e.contains("TLS") && e.contains("cannot reach"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
