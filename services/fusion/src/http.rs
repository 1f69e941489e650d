//! `capsule.v1.Sessions` over HTTP/JSON, for hospital systems without gRPC (`--http-addr`):
//! the same calls, the same bearer tokens and scopes, the same audit trail (each handler calls
//! the gRPC service's method in process). Documented by `services/fusion/openapi.json`, which
//! the tests check against [`ROUTES`].
//!
//! | route | call |
//! | --- | --- |
//! | `GET /v1/sessions` | `ListSessions` (query: `patient_id`, `procedure_id`, `status`, `model_version`, `started_from_unix_ns`, `started_before_unix_ns`, `limit`, `offset`) |
//! | `GET /v1/sessions/{uid}` | `GetSession` (query: `summary_only=true`) |
//! | `GET /v1/sessions/{uid}/events` | `WatchSession` as server-sent events (`estimate` events, then `end`, or `error`) |
//! | `GET /v1/sessions/{uid}/export/{format}` | `ExportSession` (`tum`, `csv`, `fhir`, `mcap`) |
//! | `DELETE /v1/sessions/{uid}` | `DeleteSession` |
//! | `GET /v1/audit` | `ListAudit` (query: `from_unix_ns`, `identity`, `uid`, `limit`) |
//! | `GET /v1/openapi.json` | this API's description (open) |
//!
//! Errors are JSON `{"code": "NOT_FOUND", "message": "..."}` with the HTTP status of the gRPC
//! code. The listener speaks HTTP/1.1 over TLS when the gRPC port does: the same certificate,
//! key and client CA (`--tls-cert`, `--tls-key`, `--tls-client-ca`: mutual TLS when the gRPC
//! side requires client certificates), reloaded with them (a rotation applies to the next
//! connection), ALPN `http/1.1`; a plaintext client's connection is dropped at the handshake.
//! Without TLS it is plaintext and refuses an address other than loopback unless `--insecure`
//! (behind a TLS-terminating proxy).

use std::collections::HashMap;
use std::convert::Infallible;
use std::net::SocketAddr;

use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use capsule_proto::v1;
use capsule_proto::v1::sessions_server::Sessions;
use capsule_service::auth::Credentials;
use capsule_service::reload::Reloadable;
use serde_json::{Value, json};
use tokio_stream::StreamExt as _;

use crate::catalog::{SessionsService, source_name, status_name, status_to_wire};

/// The API's description, served at `/v1/openapi.json`.
pub const OPENAPI: &str = include_str!("../openapi.json");

/// Every (method, path template) served; the tests hold `openapi.json` against it.
pub const ROUTES: &[(&str, &str)] = &[
    ("get", "/v1/sessions"),
    ("get", "/v1/sessions/{uid}"),
    ("delete", "/v1/sessions/{uid}"),
    ("get", "/v1/sessions/{uid}/events"),
    ("get", "/v1/sessions/{uid}/export/{format}"),
    ("get", "/v1/audit"),
    ("get", "/v1/openapi.json"),
];

#[derive(Clone)]
struct App {
    service: SessionsService,
    credentials: Option<Reloadable<Credentials>>,
}

/// Serves the API on `addr` until `shutdown`, over TLS with `tls` (the gRPC server's reloaded
/// configuration), else plaintext; returns the bound address.
pub async fn serve(
    addr: SocketAddr,
    insecure: bool,
    service: SessionsService,
    credentials: Option<Reloadable<Credentials>>,
    tls: Option<Reloadable<capsule_service::tls::ServerConfig>>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<SocketAddr, String> {
    if tls.is_none() && !addr.ip().is_loopback() && !insecure {
        return Err(format!(
            "--http-addr {addr} is not a loopback address and the HTTP/JSON API would be plaintext: give the \
             service --tls-cert/--tls-key (the API then speaks TLS with them), serve it on loopback behind a \
             TLS-terminating proxy, or pass --insecure if one is in front"
        ));
    }
    let app = App { service, credentials };
    let router = axum::Router::new()
        .route("/v1/sessions", get(list))
        .route("/v1/sessions/{uid}", get(get_one).delete(delete))
        .route("/v1/sessions/{uid}/events", get(events))
        .route("/v1/sessions/{uid}/export/{format}", get(export))
        .route("/v1/audit", get(audit))
        .route("/v1/openapi.json", get(|| async { ([(header::CONTENT_TYPE, "application/json")], OPENAPI) }))
        .with_state(app);
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| format!("--http-addr {addr}: {e}"))?;
    let bound = listener.local_addr().map_err(|e| e.to_string())?;
    let tls_on = tls.is_some();
    match tls {
        Some(config) => {
            let listener =
                TlsListener { incoming: capsule_service::tls::http1_tls_incoming(listener, config), local: bound };
            tokio::spawn(async move {
                if let Err(e) = axum::serve(listener, router).with_graceful_shutdown(shutdown).await {
                    tracing::warn!(error = %e, "HTTP/JSON API stopped");
                }
            });
        }
        None => {
            tokio::spawn(async move {
                if let Err(e) = axum::serve(listener, router).with_graceful_shutdown(shutdown).await {
                    tracing::warn!(error = %e, "HTTP/JSON API stopped");
                }
            });
        }
    }
    tracing::info!(%bound, tls = tls_on, "HTTP/JSON sessions API listening");
    Ok(bound)
}

/// The TLS connections of [`capsule_service::tls::http1_tls_incoming`] as axum's listener
/// (handshakes bounded in number and time there; a failed one never reaches axum).
struct TlsListener {
    incoming: tokio_stream::wrappers::ReceiverStream<Result<capsule_service::tls::TlsStream, std::io::Error>>,
    local: SocketAddr,
}

impl axum::serve::Listener for TlsListener {
    type Io = capsule_service::tls::TlsStream;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            match self.incoming.next().await {
                Some(Ok(tls)) => {
                    let peer = tls.get_ref().0.peer_addr().unwrap_or(self.local);
                    return (tls, peer);
                }
                Some(Err(e)) => tracing::debug!(error = %e, "HTTP/JSON API: a connection failed before TLS"),
                // The acceptor stopped (it does only when this listener is dropped): no more.
                None => std::future::pending::<()>().await,
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

fn http_status(code: tonic::Code) -> StatusCode {
    use tonic::Code as C;
    match code {
        C::Ok => StatusCode::OK,
        C::InvalidArgument | C::OutOfRange => StatusCode::BAD_REQUEST,
        C::Unauthenticated => StatusCode::UNAUTHORIZED,
        C::PermissionDenied => StatusCode::FORBIDDEN,
        C::NotFound => StatusCode::NOT_FOUND,
        C::AlreadyExists | C::Aborted => StatusCode::CONFLICT,
        C::FailedPrecondition => StatusCode::PRECONDITION_FAILED,
        C::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
        C::Unimplemented => StatusCode::NOT_IMPLEMENTED,
        C::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        C::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
        C::Cancelled | C::Unknown | C::Internal | C::DataLoss => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

fn code_name(code: tonic::Code) -> String {
    // `NotFound` -> `NOT_FOUND`, as gRPC spells the codes.
    let mut out = String::new();
    for (i, c) in format!("{code:?}").chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

fn error(status: &tonic::Status) -> Response {
    let body = json!({ "code": code_name(status.code()), "message": status.message() });
    (http_status(status.code()), [(header::CONTENT_TYPE, "application/json")], body.to_string()).into_response()
}

fn ok_json(v: &Value) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], v.to_string()).into_response()
}

/// A gRPC request for `method` of `capsule.v1.Sessions`, authorized as the gRPC layer would.
fn authorized<T>(app: &App, method: &str, headers: &HeaderMap, message: T) -> Result<tonic::Request<T>, Response> {
    let mut request = tonic::Request::new(message);
    if let Some(creds) = &app.credentials {
        let header = headers.get(header::AUTHORIZATION).and_then(|h| h.to_str().ok());
        match creds.get().authorize(&format!("/capsule.v1.Sessions/{method}"), header) {
            Ok(Some(identity)) => {
                request.extensions_mut().insert(identity);
            }
            Ok(None) => {}
            Err(status) => return Err(error(&status)),
        }
    }
    Ok(request)
}

/// The query string's `key=value` pairs, percent-decoded.
fn query(raw: Option<String>) -> Result<HashMap<String, String>, Response> {
    let mut out = HashMap::new();
    for pair in raw.unwrap_or_default().split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        let (k, v) = (decode(k), decode(v));
        match (k, v) {
            (Some(k), Some(v)) => {
                out.insert(k, v);
            }
            _ => return Err(error(&tonic::Status::invalid_argument("the query string is not valid percent-encoding"))),
        }
    }
    Ok(out)
}

fn decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = std::str::from_utf8(bytes.get(i + 1..i + 3)?).ok()?;
                out.push(u8::from_str_radix(hex, 16).ok()?);
                i += 2;
            }
            b => out.push(b),
        }
        i += 1;
    }
    String::from_utf8(out).ok()
}

fn number<T: std::str::FromStr + Default>(q: &HashMap<String, String>, key: &str) -> Result<T, Response> {
    match q.get(key) {
        None => Ok(T::default()),
        Some(v) => v.parse().map_err(|_| {
            error(&tonic::Status::invalid_argument(format!(
                "query parameter {key}={v:?} is not a non-negative integer"
            )))
        }),
    }
}

fn summary_json(s: &v1::SessionSummary) -> Value {
    json!({
        "uid": s.uid,
        "session_id": s.session_id,
        "patient_id": s.patient_id,
        "procedure_id": s.procedure_id,
        "identity": s.identity,
        "model_version": s.model_version,
        "camera": s.camera,
        "started_unix_ns": s.started_unix_ns,
        "ended_unix_ns": s.ended_unix_ns,
        "status": status_name(s.status),
        "status_message": s.status_message,
        "recorded": s.recorded,
        "keyframes": s.keyframes,
        "replica": s.replica,
    })
}

fn estimate_json(e: &v1::PoseEstimate) -> Value {
    let pose = e.pose.as_ref();
    let p = pose.and_then(|p| p.position_m).unwrap_or_default();
    let q = pose.and_then(|p| p.orientation).unwrap_or_default();
    let source = source_name(e.source);
    let magnet = e.magnetic.as_ref().and_then(|m| m.position_m).map(|m| json!([m.x, m.y, m.z]));
    json!({
        "sequence": e.sequence,
        "timestamp_ns": e.timestamp_ns,
        "position_m": [p.x, p.y, p.z],
        "orientation_wxyz": [q.w, q.x, q.y, q.z],
        "source": source,
        "keyframe": e.keyframe,
        "magnet_position_m": magnet,
        "latency_ns": e.latency.map(|l| l.total_ns),
        "covariance": e.covariance.as_ref().map(covariance_json),
    })
}

/// An estimate's covariance (`PoseCovariance`): `pose` (36, row-major, or null), `position`
/// (9), and the per-axis sigmas.
fn covariance_json(c: &v1::PoseCovariance) -> Value {
    let vector = |v: Option<v1::Vector3>| v.map(|v| json!([v.x, v.y, v.z]));
    json!({
        "pose": (!c.pose.is_empty()).then_some(&c.pose),
        "position": c.position,
        "position_sigma_m": vector(c.position_sigma_m),
        "rotation_sigma_rad": vector(c.rotation_sigma_rad),
    })
}

async fn list(State(app): State<App>, headers: HeaderMap, RawQuery(raw): RawQuery) -> Response {
    let q = match query(raw) {
        Ok(q) => q,
        Err(r) => return r,
    };
    let status = match q.get("status").map(String::as_str) {
        None | Some("") => v1::SessionStatus::Unspecified,
        Some(name) if let Some(status) = capsule_store::Status::parse(name) => status_to_wire(status),
        Some(other) => {
            return error(&tonic::Status::invalid_argument(format!(
                "status={other:?}: use running, completed, cancelled, failed or interrupted"
            )));
        }
    };
    let numbers = (|| {
        Ok::<_, Response>((
            number(&q, "started_from_unix_ns")?,
            number(&q, "started_before_unix_ns")?,
            number(&q, "limit")?,
            number(&q, "offset")?,
        ))
    })();
    let (from, before, limit, offset) = match numbers {
        Ok(n) => n,
        Err(r) => return r,
    };
    let text = |k: &str| q.get(k).cloned().unwrap_or_default();
    let message = v1::ListSessionsRequest {
        patient_id: text("patient_id"),
        procedure_id: text("procedure_id"),
        status: status as i32,
        model_version: text("model_version"),
        started_from_unix_ns: from,
        started_before_unix_ns: before,
        limit,
        offset,
    };
    let request = match authorized(&app, "ListSessions", &headers, message) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match app.service.list_sessions(request).await {
        Ok(r) => ok_json(&json!({ "sessions": r.into_inner().sessions.iter().map(summary_json).collect::<Vec<_>>() })),
        Err(s) => error(&s),
    }
}

async fn get_one(
    State(app): State<App>,
    headers: HeaderMap,
    Path(uid): Path<String>,
    RawQuery(raw): RawQuery,
) -> Response {
    let q = match query(raw) {
        Ok(q) => q,
        Err(r) => return r,
    };
    let summary_only = q.get("summary_only").is_some_and(|v| v == "true" || v == "1");
    let request = match authorized(&app, "GetSession", &headers, v1::GetSessionRequest { uid, summary_only }) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match app.service.get_session(request).await {
        Ok(r) => {
            let d = r.into_inner();
            ok_json(&json!({
                "session": d.session.as_ref().map(summary_json),
                "estimates": d.estimates.iter().map(estimate_json).collect::<Vec<_>>(),
            }))
        }
        Err(s) => error(&s),
    }
}

async fn delete(State(app): State<App>, headers: HeaderMap, Path(uid): Path<String>) -> Response {
    let request = match authorized(&app, "DeleteSession", &headers, v1::DeleteSessionRequest { uid }) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match app.service.delete_session(request).await {
        Ok(r) => ok_json(&json!({ "recording_deleted": r.into_inner().recording_deleted })),
        Err(s) => error(&s),
    }
}

async fn export(State(app): State<App>, headers: HeaderMap, Path((uid, format)): Path<(String, String)>) -> Response {
    let format = match format.as_str() {
        "tum" => v1::ExportFormat::Tum,
        "csv" => v1::ExportFormat::Csv,
        "fhir" => v1::ExportFormat::Fhir,
        "mcap" => v1::ExportFormat::Mcap,
        other => {
            return error(&tonic::Status::invalid_argument(format!(
                "export format {other:?}: use tum, csv, fhir or mcap"
            )));
        }
    };
    let message = v1::ExportSessionRequest { uid, format: format as i32 };
    let request = match authorized(&app, "ExportSession", &headers, message) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let mut stream = match app.service.export_session(request).await {
        Ok(r) => r.into_inner(),
        Err(s) => return error(&s),
    };
    let (mut kind, mut data) = (String::new(), Vec::new());
    while let Some(chunk) = stream.next().await {
        match chunk {
            Ok(c) => {
                if kind.is_empty() {
                    kind = c.content_type;
                }
                data.extend_from_slice(&c.data);
            }
            Err(s) => return error(&s),
        }
    }
    ([(header::CONTENT_TYPE, kind)], data).into_response()
}

async fn events(State(app): State<App>, headers: HeaderMap, Path(uid): Path<String>) -> Response {
    let request = match authorized(&app, "WatchSession", &headers, v1::WatchSessionRequest { uid }) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let stream = match app.service.watch_session(request).await {
        Ok(r) => r.into_inner(),
        Err(s) => return error(&s),
    };
    // Each estimate an `estimate` event; the end an `end` event; a DATA_LOSS (fell behind) or
    // another error an `error` event, after which the stream closes.
    let events = stream
        .map(|item| match item {
            Ok(e) => (Event::default().event("estimate").data(estimate_json(&e).to_string()), false),
            Err(s) => (
                Event::default()
                    .event("error")
                    .data(json!({ "code": code_name(s.code()), "message": s.message() }).to_string()),
                true,
            ),
        })
        .chain(tokio_stream::once((Event::default().event("end").data("{}"), true)));
    let mut done = false;
    let events = events.map_while(move |(event, last)| {
        if done {
            return None;
        }
        done = last;
        Some(Ok::<_, Infallible>(event))
    });
    Sse::new(events).into_response()
}

async fn audit(State(app): State<App>, headers: HeaderMap, RawQuery(raw): RawQuery) -> Response {
    let q = match query(raw) {
        Ok(q) => q,
        Err(r) => return r,
    };
    let numbers = (|| Ok::<_, Response>((number(&q, "from_unix_ns")?, number(&q, "limit")?)))();
    let (from, limit) = match numbers {
        Ok(n) => n,
        Err(r) => return r,
    };
    let message = v1::ListAuditRequest {
        from_unix_ns: from,
        identity: q.get("identity").cloned().unwrap_or_default(),
        uid: q.get("uid").cloned().unwrap_or_default(),
        limit,
    };
    let request = match authorized(&app, "ListAudit", &headers, message) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match app.service.list_audit(request).await {
        Ok(r) => ok_json(&json!({
            "records": r.into_inner().records.iter().map(|a| json!({
                "at_unix_ns": a.at_unix_ns,
                "identity": a.identity,
                "action": a.action,
                "uid": a.uid,
                "detail": a.detail,
            })).collect::<Vec<_>>()
        })),
        Err(s) => error(&s),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn codes_are_spelled_as_grpc_does() {
        assert_eq!(code_name(tonic::Code::NotFound), "NOT_FOUND");
        assert_eq!(code_name(tonic::Code::DataLoss), "DATA_LOSS");
        assert_eq!(code_name(tonic::Code::Unauthenticated), "UNAUTHENTICATED");
    }

    #[test]
    fn queries_are_percent_decoded() {
        let q = query(Some("patient_id=MRN%2F1+2&limit=5".into())).ok().unwrap();
        assert_eq!(q["patient_id"], "MRN/1 2");
        assert_eq!(q["limit"], "5");
        assert!(query(Some("a=%zz".into())).is_err());
    }
}
