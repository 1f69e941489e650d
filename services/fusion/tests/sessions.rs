//! `capsule.v1.Sessions` over the session store: a session lands in the store and is listed,
//! got, watched, exported (TUM, CSV, FHIR, MCAP), deleted and audited; live watchers follow a
//! running session, one that never reads is cut off with DATA_LOSS while the others and the
//! session lose nothing; a locked database does not hold a session up, and the store is
//! complete once the lock goes.
#![allow(clippy::unwrap_used)]

mod common;

use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::sessions_client::SessionsClient;
use common::*;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

fn with_store(c: &mut ChainConfig) {
    c.fusion.store_url = String::new(); // the data directory's sqlite://.../sessions.db
    c.fusion.default_model = "magnetic-kalman".into();
}

fn sessions_client(chain: &Chain) -> SessionsClient<Channel> {
    let channel = Channel::from_shared(url(&chain.fusion)).unwrap().connect_lazy();
    SessionsClient::new(channel)
}

async fn wait_for<T>(what: &str, mut f: impl AsyncFnMut() -> Option<T>) -> T {
    for _ in 0..200 {
        if let Some(v) = f().await {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("timed out waiting for {what}");
}

async fn export(client: &mut SessionsClient<Channel>, uid: &str, format: v1::ExportFormat) -> (String, Vec<u8>) {
    let mut stream = client
        .export_session(v1::ExportSessionRequest { uid: uid.into(), format: format as i32 })
        .await
        .unwrap()
        .into_inner();
    let (mut kind, mut data) = (String::new(), Vec::new());
    while let Some(chunk) = stream.message().await.unwrap() {
        if kind.is_empty() {
            kind = chunk.content_type;
        }
        data.extend_from_slice(&chunk.data);
    }
    (kind, data)
}

fn position(e: &v1::PoseEstimate) -> [f64; 3] {
    let p = e.pose.as_ref().unwrap().position_m.unwrap();
    [p.x, p.y, p.z]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_lands_in_the_store_and_is_listed_got_watched_exported_deleted_and_audited() {
    lands_and_is_served(None).await;
}

/// The same on PostgreSQL (a throwaway server from the Debian package; SKIPPED without it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_on_postgres() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("fusion-sessions") else { return };
    lands_and_is_served(Some(pg.url.clone())).await;
}

async fn lands_and_is_served(store_url: Option<String>) {
    let mut chain = start_chain(|c| {
        with_store(c);
        if let Some(url) = store_url {
            c.fusion.store_url = url;
        }
    })
    .await;
    let s = Synthetic::default();
    let mut start = s.start("ward-7-run");
    start.record = true;
    start.patient_id = "MRN-000123".into();
    start.procedure_id = "EX-2026-9".into();
    let mut messages = vec![start_input(start)];
    messages.extend(s.inputs(40));
    messages.push(end_input());
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let sent: Vec<_> = collect(&mut stream).await.unwrap().into_iter().filter(|e| e.error.is_none()).collect();
    assert!(sent.len() >= 3, "{} estimates", sent.len());

    let mut client = sessions_client(&chain);
    let by_patient = v1::ListSessionsRequest { patient_id: "MRN-000123".into(), ..Default::default() };
    let summary = wait_for("the session's end in the store", async || {
        let list = client.list_sessions(by_patient.clone()).await.unwrap().into_inner().sessions;
        list.into_iter().find(|s| s.status == v1::SessionStatus::Completed as i32)
    })
    .await;
    assert_eq!(summary.session_id, "ward-7-run");
    assert_eq!(summary.procedure_id, "EX-2026-9");
    assert_eq!(summary.model_version, "magnetic-kalman");
    assert!(summary.recorded && summary.ended_unix_ns >= summary.started_unix_ns);
    assert_eq!(summary.keyframes as usize, sent.iter().filter(|e| e.keyframe).count());
    let other = v1::ListSessionsRequest { patient_id: "MRN-999".into(), ..Default::default() };
    assert!(client.list_sessions(other).await.unwrap().into_inner().sessions.is_empty());

    // Get: the stored trajectory is what the client received.
    let uid = summary.uid.clone();
    let detail =
        client.get_session(v1::GetSessionRequest { uid: uid.clone(), summary_only: false }).await.unwrap().into_inner();
    assert_eq!(detail.estimates.len(), sent.len());
    for (stored, got) in detail.estimates.iter().zip(&sent) {
        assert_eq!((stored.sequence, stored.source, stored.keyframe), (got.sequence, got.source, got.keyframe));
        assert_eq!(position(stored), position(got));
    }
    // Watch of a finished session: the stored estimates, then the end.
    let mut watch = client.watch_session(v1::WatchSessionRequest { uid: uid.clone() }).await.unwrap().into_inner();
    assert_eq!(collect(&mut watch).await.unwrap().len(), sent.len());

    // Exports.
    let (kind, tum) = export(&mut client, &uid, v1::ExportFormat::Tum).await;
    assert_eq!(kind, "text/plain");
    let tum = String::from_utf8(tum).unwrap();
    assert_eq!(tum.lines().count(), sent.len());
    let first: Vec<f64> = tum.lines().next().unwrap().split(' ').map(|v| v.parse().unwrap()).collect();
    assert_eq!(first.len(), 8);
    assert!((first[1] - position(&sent[0])[0]).abs() < 1e-9);
    let (_, csv) = export(&mut client, &uid, v1::ExportFormat::Csv).await;
    assert!(String::from_utf8(csv).unwrap().starts_with("sequence,timestamp_ns,source,keyframe,"));
    let (kind, fhir) = export(&mut client, &uid, v1::ExportFormat::Fhir).await;
    assert_eq!(kind, "application/fhir+json");
    let bundle: serde_json::Value = serde_json::from_slice(&fhir).unwrap();
    assert_eq!(bundle["resourceType"], "Bundle");
    let procedure = &bundle["entry"][0]["resource"];
    assert_eq!(procedure["resourceType"], "Procedure");
    assert_eq!(procedure["status"], "completed");
    assert_eq!(procedure["subject"]["identifier"]["value"], "MRN-000123");
    assert_eq!(procedure["identifier"][0]["value"], "EX-2026-9");
    let (kind, mcap) = export(&mut client, &uid, v1::ExportFormat::Mcap).await;
    assert_eq!(kind, "application/x-mcap");
    assert!(mcap.starts_with(b"\x89MCAP0\r\n"), "an MCAP file");
    let bad = client.export_session(v1::ExportSessionRequest { uid: uid.clone(), format: 0 }).await.unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);

    // Delete takes the recording with it.
    let recordings = || {
        std::fs::read_dir(&chain.data_dir)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "mcap"))
            .count()
    };
    assert_eq!(recordings(), 1);
    let deleted = client.delete_session(v1::DeleteSessionRequest { uid: uid.clone() }).await.unwrap().into_inner();
    assert!(deleted.recording_deleted);
    assert_eq!(recordings(), 0);
    let gone = client.get_session(v1::GetSessionRequest { uid: uid.clone(), summary_only: true }).await.unwrap_err();
    assert_eq!(gone.code(), tonic::Code::NotFound);

    // The audit trail has every call, and no patient identifier in its text.
    let audit = client
        .list_audit(v1::ListAuditRequest { uid: uid.clone(), ..Default::default() })
        .await
        .unwrap()
        .into_inner()
        .records;
    let actions: Vec<&str> = audit.iter().map(|r| r.action.as_str()).collect();
    // The audit query itself is audited before it answers.
    let expected = ["get", "watch", "export:tum", "export:csv", "export:fhir", "export:mcap", "delete", "audit"];
    assert_eq!(actions, expected, "{audit:?}");
    assert!(audit.iter().all(|r| r.identity == "anonymous"));
    let all = client.list_audit(v1::ListAuditRequest::default()).await.unwrap().into_inner().records;
    let list = all.iter().find(|r| r.action == "list").unwrap();
    assert_eq!(list.detail, "filters: patient");
    assert!(all.iter().all(|r| !r.detail.contains("MRN") && !r.uid.contains("MRN")));
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_patient_id_is_refused_and_delete_waits_for_the_end() {
    let mut chain = start_chain(with_store).await;
    let s = Synthetic::default();
    let mut start = s.start("bad-id");
    start.patient_id = "x".repeat(65);
    let status = localize_error(&mut chain.client, vec![start_input(start)]).await;
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("patient_id must be 1-64 printable ASCII"), "{}", status.message());
    assert!(!status.message().contains("xxxx"), "the message does not repeat the identifier");

    // A running session cannot be deleted.
    let (tx, rx) = mpsc::channel(256);
    tx.send(start_input(s.start("running"))).await.unwrap();
    let mut stream = chain.client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();
    for m in s.inputs(10) {
        tx.send(m).await.unwrap();
    }
    let _first = stream.message().await.unwrap().unwrap();
    let mut client = sessions_client(&chain);
    let running = v1::ListSessionsRequest { status: v1::SessionStatus::Running as i32, ..Default::default() };
    let uid = wait_for("the running session in the store", async || {
        client.list_sessions(running.clone()).await.unwrap().into_inner().sessions.pop().map(|s| s.uid)
    })
    .await;
    let refused = client.delete_session(v1::DeleteSessionRequest { uid: uid.clone() }).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::FailedPrecondition);
    tx.send(end_input()).await.unwrap();
    collect(&mut stream).await.unwrap();
    chain.stop().await;
}

/// Ten subscribers watch a running session (answered every frame); one of them never reads,
/// over a connection with a tiny HTTP/2 window. The nine get every estimate the client got, in
/// order; the tenth is cut off with DATA_LOSS; the session is not held up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_watchers_follow_a_live_session_and_one_that_never_reads_is_cut_off_alone() {
    let mut chain = start_chain(|c| {
        with_store(c);
        c.fusion.estimate_every_frame = true;
        c.fusion.watch_buffer = 64;
    })
    .await;
    let s = Synthetic::default();
    let (tx, rx) = mpsc::channel(1024);
    tx.send(start_input(s.start("watched"))).await.unwrap();
    let mut stream = chain.client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let inputs = s.inputs(300);
    // A few frames first, so the session is in the store.
    let mut inputs = inputs.into_iter();
    for m in inputs.by_ref().take(40) {
        tx.send(m).await.unwrap();
    }
    let mut received = vec![stream.message().await.unwrap().unwrap()];
    let mut client = sessions_client(&chain);
    let running = v1::ListSessionsRequest { status: v1::SessionStatus::Running as i32, ..Default::default() };
    let uid = wait_for("the running session in the store", async || {
        client.list_sessions(running.clone()).await.unwrap().into_inner().sessions.pop().map(|s| s.uid)
    })
    .await;

    let mut readers = Vec::new();
    for _ in 0..9 {
        let mut c = sessions_client(&chain);
        let uid = uid.clone();
        readers.push(tokio::spawn(async move {
            let mut w = c.watch_session(v1::WatchSessionRequest { uid }).await.unwrap().into_inner();
            collect(&mut w).await.unwrap()
        }));
    }
    let tiny = Channel::from_shared(url(&chain.fusion))
        .unwrap()
        .initial_stream_window_size(Some(1024))
        .initial_connection_window_size(Some(1024))
        .connect()
        .await
        .unwrap();
    let mut stalled = SessionsClient::new(tiny)
        .watch_session(v1::WatchSessionRequest { uid: uid.clone() })
        .await
        .unwrap()
        .into_inner();

    for m in inputs {
        tx.send(m).await.unwrap();
    }
    tx.send(end_input()).await.unwrap();
    received.extend(collect(&mut stream).await.unwrap());
    let received: Vec<_> = received.into_iter().filter(|e| e.error.is_none()).collect();
    assert!(received.len() >= 290, "an estimate per frame: {}", received.len());

    for r in readers {
        let got = r.await.unwrap();
        assert_eq!(got.len(), received.len(), "a reading watcher gets every estimate");
        for (a, b) in got.iter().zip(&received) {
            assert_eq!((a.sequence, position(a)), (b.sequence, position(b)));
        }
    }
    // The stalled one, read only now: a prefix, then DATA_LOSS.
    match collect(&mut stalled).await {
        Err((status, prefix)) => {
            assert_eq!(status.code(), tonic::Code::DataLoss, "{status:?}");
            assert!(status.message().contains("fell"), "{}", status.message());
            assert!(prefix.len() < received.len());
        }
        Ok(all) => panic!("the stalled watcher got all {} estimates: its buffers were not bounded", all.len()),
    }
    chain.stop().await;
}

/// SQLite's write lock held by another connection for the whole session: the session gets
/// every estimate as without a store; once the lock goes, the store catches up completely.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_locked_database_does_not_hold_a_session_up_and_the_store_catches_up() {
    use sqlx::Connection;
    let data = scratch("locked-db");
    let url = format!("sqlite://{}", data.join("sessions.db").display());
    let store = capsule_store::Store::open(&url).await.unwrap();
    let mut chain = start_chain(|c| {
        with_store(c);
        c.fusion.store_url = url.clone();
    })
    .await;
    let mut locker = sqlx::AnyConnection::connect(&url).await.unwrap();
    sqlx::query("BEGIN EXCLUSIVE").execute(&mut locker).await.unwrap();

    let s = Synthetic::default();
    let mut messages = vec![start_input(s.start("locked"))];
    messages.extend(s.inputs(40));
    messages.push(end_input());
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let sent: Vec<_> = collect(&mut stream).await.unwrap().into_iter().filter(|e| e.error.is_none()).collect();
    assert!(sent.len() >= 3);
    assert!(store.list(&capsule_store::Filter::default()).await.unwrap().is_empty(), "nothing written while locked");

    sqlx::query("ROLLBACK").execute(&mut locker).await.unwrap();
    let session = wait_for("the store to catch up", async || {
        let list = store.list(&capsule_store::Filter::default()).await.unwrap();
        list.into_iter().find(|s| s.status == capsule_store::Status::Completed)
    })
    .await;
    assert_eq!(store.trajectory(&session.uid).await.unwrap().len(), sent.len(), "nothing lost");
    chain.stop().await;
}

/// Whether a row-major `n`x`n` matrix is symmetric and positive semi-definite (to rounding).
fn psd(values: &[f64], n: usize) -> bool {
    let m = nalgebra::DMatrix::from_row_slice(n, n, values);
    let scale = m.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let symmetric = (0..n).all(|r| (0..n).all(|c| (m[(r, c)] - m[(c, r)]).abs() <= 1e-12 * scale));
    symmetric && m.symmetric_eigenvalues().iter().all(|&v| v >= -1e-9 * scale)
}

/// Checks a filter's covariance: the shapes its model gives, positive semi-definite, the
/// position block and the sigmas consistent with the whole.
fn check_covariance(c: &v1::PoseCovariance, whole_pose: bool, what: &str) {
    assert_eq!(c.position.len(), 9, "{what}");
    assert!(psd(&c.position, 3), "{what}: {:?}", c.position);
    assert!(c.position.iter().step_by(4).all(|&v| v > 0.0), "{what}: a positive variance on every axis");
    let s = c.position_sigma_m.unwrap();
    assert_eq!([s.x, s.y, s.z], [c.position[0].sqrt(), c.position[4].sqrt(), c.position[8].sqrt()], "{what}");
    if whole_pose {
        assert_eq!(c.pose.len(), 36, "{what}");
        assert!(psd(&c.pose, 6), "{what}: {:?}", c.pose);
        let block: Vec<f64> = (0..9).map(|i| c.pose[(i / 3) * 6 + i % 3]).collect();
        assert_eq!(block, c.position, "{what}: the position block of the pose covariance");
        let r = c.rotation_sigma_rad.unwrap();
        assert_eq!([r.x, r.y, r.z], [c.pose[21].sqrt(), c.pose[28].sqrt(), c.pose[35].sqrt()], "{what}");
    } else {
        assert!(c.pose.is_empty() && c.rotation_sigma_rad.is_none(), "{what}: no rotation block");
    }
}

/// A filter model's estimates carry its covariance, streamed and stored alike (GetSession,
/// WatchSession, CSV, FHIR); a plain network's carry none, and its exports make none up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estimates_carry_their_filters_covariance_to_the_client_and_the_store_and_none_without_a_filter() {
    let mut chain = start_chain(with_store).await;
    let (_, fusion_version, _) = registry();
    let mut client = sessions_client(&chain);
    // (model, whether it has a covariance, whether a whole pose covariance)
    let cases = [
        ("magnetic-kalman".to_string(), true, false),
        ("ekf-vo".to_string(), true, true),
        (format!("{fusion_version}+ekf"), true, true),
        (fusion_version.clone(), false, false),
    ];
    for (i, (model, filtered, whole)) in cases.iter().enumerate() {
        let s = Synthetic::default();
        let session_id = format!("covariance-{i}");
        let mut start = s.start(&session_id);
        start.model_version = model.clone();
        let mut messages = vec![start_input(start)];
        messages.extend(s.inputs(30));
        messages.push(end_input());
        let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
        let sent: Vec<_> = collect(&mut stream).await.unwrap().into_iter().filter(|e| e.error.is_none()).collect();
        assert!(sent.len() >= 3, "{model}: {} estimates", sent.len());
        for e in &sent {
            match (&e.covariance, filtered) {
                (Some(c), true) => check_covariance(c, *whole, model),
                (None, false) => {}
                (c, _) => panic!("{model}: covariance {c:?} on estimate {}", e.sequence),
            }
        }

        let summary = wait_for("the session's end in the store", async || {
            let list = client.list_sessions(v1::ListSessionsRequest::default()).await.unwrap().into_inner().sessions;
            list.into_iter().find(|s| s.session_id == session_id && s.status == v1::SessionStatus::Completed as i32)
        })
        .await;
        let uid = summary.uid;
        let detail = client
            .get_session(v1::GetSessionRequest { uid: uid.clone(), summary_only: false })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(detail.estimates.len(), sent.len(), "{model}");
        for (stored, got) in detail.estimates.iter().zip(&sent) {
            assert_eq!(stored.sequence, got.sequence);
            assert_eq!(stored.covariance, got.covariance, "{model}: the stored covariance is the one streamed");
        }
        let mut watch = client.watch_session(v1::WatchSessionRequest { uid: uid.clone() }).await.unwrap().into_inner();
        let watched = collect(&mut watch).await.unwrap();
        assert_eq!(
            watched.iter().map(|e| e.covariance.clone()).collect::<Vec<_>>(),
            sent.iter().map(|e| e.covariance.clone()).collect::<Vec<_>>(),
            "{model}"
        );

        let (_, csv) = export(&mut client, &uid, v1::ExportFormat::Csv).await;
        let csv = String::from_utf8(csv).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let (sx, srx) = (column("sigma_x_m"), column("sigma_rx_rad"));
        for (line, e) in csv.lines().skip(1).zip(&sent) {
            let fields: Vec<&str> = line.split(',').collect();
            assert_eq!(fields.len(), header.len(), "{line}");
            match &e.covariance {
                Some(c) => {
                    // Printed in the shortest form that reads back exactly.
                    let v: f64 = fields[sx].parse().unwrap();
                    assert_eq!(v, c.position_sigma_m.unwrap().x, "{model}: {line}");
                    assert_eq!(fields[srx].is_empty(), !*whole, "{model}: {line}");
                }
                None => assert!(fields[sx].is_empty() && fields[srx].is_empty(), "{model}: {line}"),
            }
        }
        let (_, fhir) = export(&mut client, &uid, v1::ExportFormat::Fhir).await;
        let bundle: serde_json::Value = serde_json::from_slice(&fhir).unwrap();
        let components = bundle["entry"][1]["resource"]["component"].as_array().unwrap().clone();
        let sigma = components.iter().find(|c| c["code"]["coding"][0]["code"] == "position-sigma-mean");
        match sigma {
            Some(c) => {
                assert!(*filtered, "{model}: no uncertainty is made up for a plain network");
                let mm = c["valueQuantity"]["value"].as_f64().unwrap();
                assert!(mm > 0.0 && mm.is_finite(), "{model}: {mm} mm");
            }
            None => assert!(!*filtered, "{model}: the filter's uncertainty is in the FHIR summary"),
        }
    }
    chain.stop().await;
}

/// One request a tiny loopback FHIR server received.
#[derive(Debug)]
struct Received {
    head: String,
    body: Vec<u8>,
}

/// A tiny loopback HTTP/1.1 server: answers each request with the next status of `statuses`
/// (the last one repeats) and hands every request over.
async fn fhir_server(statuses: Vec<u16>) -> (std::net::SocketAddr, mpsc::UnboundedReceiver<Received>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = mpsc::unbounded_channel();
    tokio::spawn(async move {
        let mut n = 0;
        loop {
            let Ok((mut tcp, _)) = listener.accept().await else { return };
            let mut raw = Vec::new();
            let mut buf = [0u8; 64 * 1024];
            // Head, then Content-Length bytes of body.
            let (head, length) = loop {
                let Ok(k) = tcp.read(&mut buf).await else { break (String::new(), 0) };
                if k == 0 {
                    break (String::new(), 0);
                }
                raw.extend_from_slice(&buf[..k]);
                if let Some(end) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
                    let head = String::from_utf8_lossy(&raw[..end]).to_string();
                    raw.drain(..end + 4);
                    let length = head
                        .lines()
                        .find_map(|l| {
                            l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().to_string())
                        })
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(0usize);
                    break (head, length);
                }
            };
            while raw.len() < length {
                match tcp.read(&mut buf).await {
                    Ok(0) | Err(_) => break,
                    Ok(k) => raw.extend_from_slice(&buf[..k]),
                }
            }
            let status = statuses[n.min(statuses.len() - 1)];
            n += 1;
            let body = r#"{"resourceType":"Bundle","type":"transaction-response"}"#;
            let answer = format!(
                "HTTP/1.1 {status} X\r\nContent-Type: application/fhir+json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = tcp.write_all(answer.as_bytes()).await;
            let _ = tcp.shutdown().await;
            let _ = tx.send(Received { head, body: raw });
        }
    });
    (addr, rx)
}

/// `--fhir-url`: each ended session's transaction Bundle is POSTed to the FHIR server with the
/// bearer token, a 503 retried, and the outcome audited; a server that refuses (4xx) is not
/// retried and the refusal is audited too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ended_session_is_pushed_to_the_fhir_server_with_retries_and_audited() {
    let (addr, mut received) = fhir_server(vec![503, 200, 400]).await;
    let token = scratch("fhir-token").join("token");
    std::fs::write(&token, "fhir-secret\n").unwrap();
    let mut chain = start_chain(|c| {
        with_store(c);
        c.fusion.fhir_url = Some(format!("http://{addr}/fhir/r4"));
        c.fusion.fhir_token_file = Some(token.clone());
    })
    .await;
    let mut client = sessions_client(&chain);
    let run = async |chain: &mut Chain, id: &str| {
        let s = Synthetic::default();
        let mut start = s.start(id);
        start.patient_id = "MRN-000777".into();
        let mut messages = vec![start_input(start)];
        messages.extend(s.inputs(20));
        messages.push(end_input());
        let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
        collect(&mut stream).await.unwrap();
    };
    run(&mut chain, "pushed").await;
    // First attempt answered 503, the retry 200.
    let first = tokio::time::timeout(Duration::from_secs(60), received.recv()).await.unwrap().unwrap();
    let second = tokio::time::timeout(Duration::from_secs(60), received.recv()).await.unwrap().unwrap();
    for r in [&first, &second] {
        assert!(r.head.starts_with("POST /fhir/r4 HTTP/1.1"), "{}", r.head);
        let lower = r.head.to_ascii_lowercase();
        assert!(lower.contains("authorization: bearer fhir-secret"), "{}", r.head);
        assert!(lower.contains("content-type: application/fhir+json"), "{}", r.head);
    }
    assert_eq!(first.body, second.body, "the retry sends the same bundle");
    let bundle: serde_json::Value = serde_json::from_slice(&second.body).unwrap();
    assert_eq!(bundle["type"], "transaction");
    assert_eq!(bundle["entry"][0]["resource"]["subject"]["identifier"]["value"], "MRN-000777");
    let uid = bundle["entry"][0]["resource"]["identifier"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["system"] == capsule_store::export::STORE_UID_SYSTEM)
        .unwrap()["value"]
        .as_str()
        .unwrap()
        .to_string();
    let audited = wait_for("the push's audit entry", async || {
        let records = client
            .list_audit(v1::ListAuditRequest { uid: uid.clone(), ..Default::default() })
            .await
            .unwrap()
            .into_inner()
            .records;
        records.into_iter().find(|r| r.action == "fhir-push")
    })
    .await;
    assert_eq!(audited.identity, "fhir-push");
    assert!(audited.detail.starts_with("created: HTTP 200 (attempt 2 of"), "{}", audited.detail);
    assert!(!audited.detail.contains("MRN"), "{}", audited.detail);

    // A refusal (400) is final: audited, not retried.
    run(&mut chain, "refused").await;
    let refused = tokio::time::timeout(Duration::from_secs(60), received.recv()).await.unwrap().unwrap();
    let bundle: serde_json::Value = serde_json::from_slice(&refused.body).unwrap();
    let other = bundle["entry"][0]["resource"]["identifier"].as_array().unwrap().last().unwrap()["value"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(other, uid);
    let audited = wait_for("the refusal's audit entry", async || {
        let records = client
            .list_audit(v1::ListAuditRequest { uid: other.clone(), ..Default::default() })
            .await
            .unwrap()
            .into_inner()
            .records;
        records.into_iter().find(|r| r.action == "fhir-push")
    })
    .await;
    assert!(audited.detail.starts_with("refused: HTTP 400 (not retried) (attempt 1 of"), "{}", audited.detail);
    // The outcomes are also Prometheus counters.
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, r#"fusion_fhir_pushes_total{outcome="pushed"}"#), 1.0, "{text}");
    assert_eq!(metric(&text, r#"fusion_fhir_pushes_total{outcome="failed"}"#), 1.0);
    assert_eq!(metric(&text, r#"fusion_fhir_pushes_total{outcome="dropped"}"#), 0.0);
    chain.stop().await;
    assert!(received.try_recv().is_err(), "the refusal was not retried");
}

/// A replica that died (its lease in the store expired, its session still `running`) is found
/// by a live fusion replica's lease task, which marks the session `interrupted`; listed with
/// that status over `ListSessions`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_live_replica_marks_the_sessions_of_a_dead_one_interrupted() {
    let chain = start_chain(|c| {
        with_store(c);
        c.fusion.store_lease_ms = 300;
    })
    .await;
    // The dead replica, written straight into the shared database: a lease that expired long
    // ago and a session it never ended.
    let url = capsule_store::Store::default_url(&chain.data_dir);
    let other = capsule_store::Store::open(&url).await.unwrap();
    other.heartbeat("dead-replica:1", 1_000, Duration::from_secs(30)).await.unwrap();
    let session = capsule_store::SessionInfo {
        uid: "0000000000000000000000000000dead".into(),
        session_id: "orphan".into(),
        patient_id: Some("MRN-1".into()),
        procedure_id: None,
        identity: None,
        model_version: "ekf-vo".into(),
        camera: "320x240".into(),
        started_ns: 2_000,
        ended_ns: None,
        status: capsule_store::Status::Running,
        status_message: None,
        recording: None,
        replica: "dead-replica:1".into(),
        keyframes: 0,
    };
    other.insert_session(&session).await.unwrap();
    let mut client = sessions_client(&chain);
    let interrupted = v1::ListSessionsRequest { status: v1::SessionStatus::Interrupted as i32, ..Default::default() };
    let found = wait_for("the orphan marked interrupted", async || {
        client.list_sessions(interrupted.clone()).await.unwrap().into_inner().sessions.pop()
    })
    .await;
    assert_eq!(found.uid, session.uid);
    assert!(found.ended_unix_ns > 0);
    assert!(found.status_message.contains("dead-replica:1") && found.status_message.contains("lease"));
    // The live replica's own lease is held (its sessions are not touched).
    let running = v1::ListSessionsRequest { status: v1::SessionStatus::Running as i32, ..Default::default() };
    assert!(client.list_sessions(running).await.unwrap().into_inner().sessions.is_empty());
    other.close().await;
    chain.stop().await;
}

/// A session running on another replica (here: written straight into the shared database by a
/// second store handle and its journal, as that replica would) is followed through the store:
/// `WatchSession` on this replica sends what the store holds, then each estimate the other
/// replica writes later, in order and exactly, and ends once that replica ends the session.
async fn follows_another_replicas_session(store_url: Option<String>) {
    let chain = start_chain(|c| {
        with_store(c);
        if let Some(url) = &store_url {
            c.fusion.store_url = url.clone();
        }
    })
    .await;
    let url = store_url.unwrap_or_else(|| capsule_store::Store::default_url(&chain.data_dir));
    let other = capsule_store::Store::open(&url).await.unwrap();
    // The other replica holds its lease, so this replica's sweep leaves its session running.
    other.heartbeat("other-replica:7", capsule_store::now_ns(), Duration::from_secs(300)).await.unwrap();
    let uid = "00000000000000000000000000000f01";
    other
        .insert_session(&capsule_store::SessionInfo {
            uid: uid.into(),
            session_id: "elsewhere".into(),
            patient_id: Some("MRN-9".into()),
            procedure_id: None,
            identity: None,
            model_version: "ekf-vo".into(),
            camera: "320x240".into(),
            started_ns: capsule_store::now_ns(),
            ended_ns: None,
            status: capsule_store::Status::Running,
            status_message: None,
            recording: None,
            replica: "other-replica:7".into(),
            keyframes: 0,
        })
        .await
        .unwrap();
    let estimate = |i: i64| capsule_store::Estimate {
        sequence: i,
        timestamp_ns: i * 33_333_333,
        source: capsule_store::Source::Fused,
        position: [0.001 * i as f64, -0.002, 0.05 + 1e-7 * i as f64],
        orientation: [1.0, 0.0, 0.0, 0.0],
        keyframe: i % 3 == 0,
        magnetic_position: None,
        latency_ns: Some(1_000_000 + i),
        covariance: None,
    };
    let (journal, task) = capsule_store::Journal::start(other.clone(), capsule_store::JournalConfig::default());
    let id: std::sync::Arc<str> = uid.into();
    for i in 1..=20 {
        journal.estimate(&id, estimate(i));
    }
    assert!(journal.flush().await);

    let mut client = sessions_client(&chain);
    let mut watch = client.watch_session(v1::WatchSessionRequest { uid: uid.into() }).await.unwrap().into_inner();
    let mut got = Vec::new();
    while got.len() < 20 {
        got.push(tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap().unwrap().unwrap());
    }
    // Written after the watch began: they arrive too, then the end.
    for i in 21..=45 {
        journal.estimate(&id, estimate(i));
        if i % 5 == 0 {
            assert!(journal.flush().await);
            tokio::time::sleep(Duration::from_millis(120)).await;
        }
    }
    journal.ended(&id, capsule_store::now_ns(), capsule_store::Status::Completed, None);
    assert!(journal.flush().await);
    while let Some(e) = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap().unwrap() {
        got.push(e);
    }
    assert_eq!(got.iter().map(|e| e.sequence).collect::<Vec<_>>(), (1..=45).collect::<Vec<u64>>());
    for e in &got {
        assert_eq!(position(e), estimate(e.sequence as i64).position, "sequence {}", e.sequence);
    }
    // The watch was audited as a follow.
    let audit =
        client.list_audit(v1::ListAuditRequest { uid: uid.into(), ..Default::default() }).await.unwrap().into_inner();
    assert!(
        audit.records.iter().any(|a| a.action == "watch" && a.detail == "followed through the store"),
        "{:?}",
        audit.records
    );
    drop(journal);
    task.await.unwrap();
    other.close().await;
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_on_another_replica_is_followed_through_the_shared_store() {
    follows_another_replicas_session(None).await;
}

/// The same on PostgreSQL, the deployment's store for several replicas (SKIPPED without it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_on_another_replica_is_followed_through_postgres() {
    let Some(pg) = capsule_store::pgtest::Postgres::start("fusion-follow") else { return };
    follows_another_replicas_session(Some(pg.url.clone())).await;
}
