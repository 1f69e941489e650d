//! The live view (`--foxglove-addr`): a Foxglove WebSocket client (protocol `foxglove.sdk.v1`,
//! as the Foxglove app speaks it) sees a running session's channels advertised under
//! `/sessions/<session_id>` (never the patient id), subscribes, and gets the camera frames as
//! sent, the estimates the gRPC client got (to the bit) with the session's timestamps, the
//! magnetic fits; the channels are unadvertised when the session ends. A client that
//! subscribes and then never reads does not hold the session up: every estimate reaches the
//! gRPC client.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::time::Duration;

use capsule_proto::v1;
use common::*;
use foxglove::messages::{CompressedImage, FrameTransform, PoseInFrame};
use futures_util::{SinkExt as _, StreamExt as _};
use prost::Message as _;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;

const PATIENT: &str = "MRN-000777";
const PROCEDURE: &str = "PROC-4242";

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

fn live_chain(c: &mut ChainConfig, backlog: usize) {
    c.fusion.foxglove_addr = Some("127.0.0.1:0".parse().unwrap());
    c.fusion.foxglove_backlog = backlog;
    // The filter over the fits: no network, a pose per keyframe from the magnetic fits.
    c.fusion.default_model = "magnetic-kalman".into();
}

fn request(addr: std::net::SocketAddr) -> tokio_tungstenite::tungstenite::handshake::client::Request {
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    request
}

async fn connect(addr: std::net::SocketAddr) -> Ws {
    let (ws, response) = tokio_tungstenite::connect_async(request(addr)).await.unwrap();
    let protocol = response.headers().get("Sec-WebSocket-Protocol").map(|v| v.to_str().unwrap().to_string());
    assert_eq!(protocol.as_deref(), Some("foxglove.sdk.v1"));
    ws
}

/// A channel the server advertised: topic and schema name.
#[derive(Debug, Clone)]
struct Advertised {
    topic: String,
    schema_name: String,
}

/// Reads text messages until `done` says the ones seen are enough (binary ones are ignored).
async fn read_json_until(ws: &mut Ws, mut done: impl FnMut(&serde_json::Value) -> bool) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let msg = tokio::time::timeout_at(deadline, ws.next()).await.expect("timed out reading the live view");
        if let Message::Text(t) = msg.unwrap().unwrap() {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if done(&v) {
                return;
            }
        }
    }
}

/// Reads until the channels of `prefix` are advertised (all `expected` of them).
async fn advertised(ws: &mut Ws, prefix: &str, expected: usize) -> BTreeMap<u64, Advertised> {
    let mut channels = BTreeMap::new();
    read_json_until(ws, |v| {
        if v["op"] == "advertise" {
            for c in v["channels"].as_array().unwrap() {
                let topic = c["topic"].as_str().unwrap().to_string();
                if topic.starts_with(prefix) {
                    let schema_name = c["schemaName"].as_str().unwrap().to_string();
                    channels.insert(c["id"].as_u64().unwrap(), Advertised { topic, schema_name });
                }
            }
        }
        channels.len() >= expected
    })
    .await;
    channels
}

async fn subscribe(ws: &mut Ws, channels: impl IntoIterator<Item = u64>) {
    // Subscription id = channel id, for simplicity.
    let subscriptions: Vec<_> = channels.into_iter().map(|id| serde_json::json!({"id": id, "channelId": id})).collect();
    let msg = serde_json::json!({"op": "subscribe", "subscriptions": subscriptions});
    ws.send(Message::Text(msg.to_string().into())).await.unwrap();
}

fn gray_to_rgb(gray: &[u8]) -> Vec<u8> {
    gray.iter().flat_map(|&g| [g, g, g]).collect()
}

/// The synthetic session's inputs, its frames as JPEG (what capsule cameras send).
fn jpeg_inputs(s: &Synthetic, frames: u64) -> Vec<v1::SessionInput> {
    let spec = capsule_sim::CameraSpec { width: s.width, height: s.height, ..capsule_sim::CAMERAS[0].clone() };
    let renderer = capsule_sim::Renderer::new(&spec);
    s.inputs(frames)
        .into_iter()
        .map(|mut m| {
            if let Some(v1::session_input::Input::Frame(f)) = &mut m.input {
                f.data = renderer.encode_jpeg(&gray_to_rgb(&f.data)).unwrap();
                f.encoding = v1::FrameEncoding::Jpeg as i32;
            }
            m
        })
        .collect()
}

fn pose_of(e: &v1::PoseEstimate) -> ([f64; 3], [f64; 4]) {
    let p = e.pose.as_ref().unwrap();
    let (t, q) = (p.position_m.unwrap(), p.orientation.unwrap());
    ([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-9)
}

const TOPICS: [(&str, &str); 6] = [
    ("/camera/image", "foxglove.CompressedImage"),
    ("/camera/image_raw", "foxglove.RawImage"),
    ("/estimate/pose", "capsule.v1.PoseEstimate"),
    ("/estimate/camera", "foxglove.PoseInFrame"),
    ("/tf", "foxglove.FrameTransform"),
    ("/magnet/fit", "foxglove.PoseInFrame"),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_follows_a_running_session_live() {
    let mut chain = start_chain(|c| live_chain(c, 256)).await;
    let addr = capsule_fusion_service::live_view_addr(&chain.fusion).expect("the live view's address");
    assert!(addr.ip().is_loopback() && addr.port() != 0, "{addr}");
    let mut ws = connect(addr).await;
    read_json_until(&mut ws, |v| v["op"] == "serverInfo").await;

    let s = Synthetic::default();
    let mut start = s.start("live-1");
    start.patient_id = PATIENT.into();
    start.procedure_id = PROCEDURE.into();
    let (tx, rx) = mpsc::channel(4096);
    tx.send(start_input(start)).await.unwrap();
    let mut stream = chain.client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();

    // The session's channels, advertised as it starts: the session id, never the patient's.
    let prefix = "/sessions/live-1/";
    let channels = advertised(&mut ws, prefix, TOPICS.len()).await;
    let by_topic: HashMap<String, (u64, String)> =
        channels.iter().map(|(id, a)| (a.topic.clone(), (*id, a.schema_name.clone()))).collect();
    for (suffix, schema) in TOPICS {
        let topic = format!("/sessions/live-1{suffix}");
        let (_, got) = by_topic.get(&topic).unwrap_or_else(|| panic!("{topic} not advertised: {channels:?}"));
        assert_eq!(got, schema, "{topic}");
    }
    for a in channels.values() {
        assert!(!a.topic.contains(PATIENT) && !a.topic.contains(PROCEDURE), "{}", a.topic);
    }
    let id = |suffix: &str| by_topic[&format!("/sessions/live-1{suffix}")].0;
    // (The client is registered before the channels are advertised to it.)
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_live_view_clients"), 1.0, "one live-view client connected");

    let (sink_tx, mut sink_rx) = mpsc::unbounded_channel::<(u64, u64, Vec<u8>)>();
    let (subscribed_tx, subscribed_rx) = oneshot::channel();
    let ids: HashSet<u64> = channels.keys().copied().collect();
    let reader = tokio::spawn(async move {
        subscribe(&mut ws, ids.iter().copied()).await;
        let _ = subscribed_tx.send(());
        // Binary messageData until every channel of the session is unadvertised.
        let mut open = ids.clone();
        let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
        while !open.is_empty() {
            let msg = tokio::time::timeout_at(deadline, ws.next()).await.expect("no unadvertise").unwrap().unwrap();
            match msg {
                Message::Binary(b) => {
                    assert_eq!(b[0], 1, "opcode messageData");
                    let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                    let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
                    sink_tx.send((u64::from(sub), log_time, b[13..].to_vec())).unwrap();
                }
                Message::Text(t) => {
                    let v: serde_json::Value = serde_json::from_str(&t).unwrap();
                    if v["op"] == "unadvertise" {
                        for c in v["channelIds"].as_array().unwrap() {
                            open.remove(&c.as_u64().unwrap());
                        }
                    }
                }
                _ => {}
            }
        }
        ws
    });
    subscribed_rx.await.unwrap();
    // The subscription is handled by the server's task for this client: give it a moment.
    tokio::time::sleep(Duration::from_millis(300)).await;

    let inputs = jpeg_inputs(&s, 60);
    let sent_jpegs: HashMap<u64, Vec<u8>> = inputs
        .iter()
        .filter_map(|m| match &m.input {
            Some(v1::session_input::Input::Frame(f)) => Some((f.timestamp_ns, f.data.clone())),
            _ => None,
        })
        .collect();
    for m in inputs {
        tx.send(m).await.unwrap();
    }
    tx.send(end_input()).await.unwrap();
    let estimates: Vec<_> = collect(&mut stream).await.unwrap().into_iter().filter(|e| e.error.is_none()).collect();
    assert!(estimates.len() >= 5, "estimates: {}", estimates.len());
    let ws =
        tokio::time::timeout(Duration::from_secs(60), reader).await.expect("the channels were not closed").unwrap();

    let mut got: HashMap<u64, Vec<(u64, Vec<u8>)>> = HashMap::new();
    while let Ok((sub, t, data)) = sink_rx.try_recv() {
        got.entry(sub).or_default().push((t, data));
    }
    let counts: BTreeMap<&str, usize> = TOPICS.iter().map(|(t, _)| (*t, got.get(&id(t)).map_or(0, Vec::len))).collect();
    eprintln!("live messages per topic: {counts:?}; gRPC estimates: {}", estimates.len());
    for suffix in ["/camera/image", "/estimate/pose", "/estimate/camera", "/tf", "/magnet/fit"] {
        assert!(got.get(&id(suffix)).is_some_and(|v| !v.is_empty()), "no messageData on {suffix}");
    }
    assert!(!got.contains_key(&id("/camera/image_raw")), "JPEG frames go to /camera/image");

    // Frames: the JPEG as sent, at the frame's time.
    for (t, data) in &got[&id("/camera/image")] {
        let img = CompressedImage::decode(&data[..]).unwrap();
        assert_eq!((img.format.as_str(), img.frame_id.as_str()), ("jpeg", "camera"));
        assert_eq!(&img.data[..], &sent_jpegs[t][..], "frame at {t} ns is the JPEG sent");
    }
    // Estimates: what the gRPC client got, to the bit, logged at their own timestamp.
    let by_seq: HashMap<(u64, bool), &v1::PoseEstimate> =
        estimates.iter().map(|e| ((e.sequence, e.keyframe), e)).collect();
    let by_time: HashMap<u64, &v1::PoseEstimate> = estimates.iter().map(|e| (e.timestamp_ns, e)).collect();
    let live_estimates = &got[&id("/estimate/pose")];
    for (t, data) in live_estimates {
        let e = v1::PoseEstimate::decode(&data[..]).unwrap();
        assert_eq!(*t, e.timestamp_ns);
        assert_eq!(by_seq[&(e.sequence, e.keyframe)], &e, "the live estimate is the one sent");
    }
    let mut compared = 0;
    for (t, data) in &got[&id("/estimate/camera")] {
        let p = PoseInFrame::decode(&data[..]).unwrap();
        assert_eq!(p.frame_id, "world");
        let pose = p.pose.unwrap();
        let (pos, q) = (pose.position.unwrap(), pose.orientation.unwrap());
        let e = by_time[t];
        let (ep, eq) = pose_of(e);
        assert!(close(&[pos.x, pos.y, pos.z], &ep) && close(&[q.x, q.y, q.z, q.w], &eq), "{p:?} vs {e:?}");
        compared += 1;
    }
    assert!(compared >= estimates.len() / 2, "{compared} live poses of {} estimates", estimates.len());
    for (t, data) in &got[&id("/tf")] {
        let tf = FrameTransform::decode(&data[..]).unwrap();
        assert_eq!((tf.parent_frame_id.as_str(), tf.child_frame_id.as_str()), ("world", "capsule/live-1"));
        let (tr, ep) = (tf.translation.unwrap(), pose_of(by_time[t]).0);
        assert!(close(&[tr.x, tr.y, tr.z], &ep));
    }
    for (t, data) in &got[&id("/magnet/fit")] {
        let p = PoseInFrame::decode(&data[..]).unwrap();
        let pos = p.pose.unwrap().position.unwrap();
        assert!(pos.x.is_finite() && pos.y.is_finite() && pos.z.is_finite());
        let ts = p.timestamp.unwrap();
        assert_eq!(u64::from(ts.sec()) * 1_000_000_000 + u64::from(ts.nsec()), *t);
    }
    drop(ws);
    chain.stop().await;
}

/// A client that subscribes to the camera and then never reads (a tiny receive buffer), next to
/// a session of large raw frames: the session finishes, every frame answered to its client.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_foxglove_client_does_not_hold_a_session_up() {
    let mut chain = start_chain(|c| {
        live_chain(c, 16);
        c.fusion.estimate_every_frame = true;
    })
    .await;
    let addr = capsule_fusion_service::live_view_addr(&chain.fusion).unwrap();
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let tcp = socket.connect(addr).await.unwrap();
    let tcp = tokio_tungstenite::MaybeTlsStream::Plain(tcp);
    let (mut stalled, _) = tokio_tungstenite::client_async(request(addr), tcp).await.unwrap();

    let s = Synthetic { width: 320, height: 240, ..Synthetic::default() };
    let (tx, rx) = mpsc::channel(4096);
    tx.send(start_input(s.start("stalled-1"))).await.unwrap();
    let mut stream = chain.client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();
    let channels = advertised(&mut stalled, "/sessions/stalled-1/", TOPICS.len()).await;
    subscribe(&mut stalled, channels.keys().copied()).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    // From here on the client reads nothing: 150 frames of 75 KiB are far more than its socket.
    let frames = 150;
    let started = std::time::Instant::now();
    for m in s.inputs(frames) {
        tx.send(m).await.unwrap();
    }
    tx.send(end_input()).await.unwrap();
    let estimates = tokio::time::timeout(Duration::from_secs(120), collect(&mut stream))
        .await
        .expect("the session was held up by the stalled live-view client")
        .unwrap();
    let answered: HashSet<u64> = estimates.iter().filter(|e| e.error.is_none()).map(|e| e.sequence).collect();
    assert!(answered.len() as u64 >= frames - 10, "an estimate per frame: {} of {frames}", answered.len());
    eprintln!("session of {frames} frames with a stalled live-view client: {:?}", started.elapsed());
    // Read only now: the client's queue was bounded, so it lost frames (the oldest) rather than
    // the session waiting or the server buffering the whole session for it.
    let image_raw = channels.iter().find(|(_, a)| a.topic.ends_with("/camera/image_raw")).map(|(id, _)| *id).unwrap();
    let mut open: HashSet<u64> = channels.keys().copied().collect();
    let mut frames_seen = 0u64;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while !open.is_empty() {
        match tokio::time::timeout_at(deadline, stalled.next()).await.expect("no unadvertise") {
            Some(Ok(Message::Binary(b))) => {
                if u64::from(u32::from_le_bytes(b[1..5].try_into().unwrap())) == image_raw {
                    frames_seen += 1;
                }
            }
            Some(Ok(Message::Text(t))) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap();
                if v["op"] == "unadvertise" {
                    for c in v["channelIds"].as_array().unwrap() {
                        open.remove(&c.as_u64().unwrap());
                    }
                }
            }
            // The server may also have dropped the client (its control queue full).
            Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
            Some(Ok(_)) => {}
        }
    }
    eprintln!("the stalled client got {frames_seen} of {frames} frames");
    assert!(frames_seen < frames, "the stalled client got every frame: its queue was not bounded");
    drop(stalled);
    chain.stop().await;
}
