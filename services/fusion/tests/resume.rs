//! Sessions survive a fusion replica (issue 20 item 4). Fusion runs as real processes (the
//! `capsule-fusion` binary, authentication on), preprocess and magloc in-process on loopback: a
//! session is streamed halfway to fusion A, A is killed (`kill -9`), fusion B (sharing A's
//! `--resume-dir`) resumes it from the token A gave, and the trajectory (the poses the client
//! got from A up to the resume point, then B's) equals an uninterrupted run's pose by pose to
//! 1e-5, for a trained network bundle of the repository's registry and for `magnetic-kalman`,
//! with the magnetic localizer's self-calibration on (its default: the snapshot carries a
//! checkpoint of the localizer's stream) and off; a snapshot without that checkpoint (an older
//! build's) resumes approximately;
//! `ekf-vo` resumes with its documented approximation (one in-band notice, every keyframe
//! answered). Refusals: a malformed token (INVALID_ARGUMENT), an unknown one (NOT_FOUND),
//! another identity's (PERMISSION_DENIED), a second resume of a running session
//! (ALREADY_EXISTS), a replica without the session's model (FAILED_PRECONDITION naming it), a
//! corrupt snapshot (DATA_LOSS), one of a newer format (FAILED_PRECONDITION); a clean end
//! removes the snapshot.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use common::{Synthetic, scratch};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

/// A trained network bundle of the repository's registry.
const NETWORK: &str = "fusion-20261217-60ed713d";
const KALMAN: &str = "magnetic-kalman";
const EKF_VO: &str = "ekf-vo";
const TOLERANCE: f64 = 1e-5;
/// Frames of the session (30 fps: 3 s, with 300 Hall samples).
const FRAMES: u64 = 90;

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn url(port: u16) -> String {
    format!("http://127.0.0.1:{port}")
}

/// A `capsule-fusion` process with a metrics port, killed (SIGKILL) when dropped.
struct Fusion {
    child: Child,
    port: u16,
    metrics: u16,
    log: PathBuf,
}

impl Fusion {
    /// Starts it with `args`; returns once both ports listen (at most 60 s).
    fn start(dir: &Path, args: &[String]) -> Self {
        let (port, metrics) = (free_port(), free_port());
        let log = dir.join(format!("fusion-{port}.log"));
        let child = Command::new(env!("CARGO_BIN_EXE_capsule-fusion"))
            .args(["--grpc-addr", &format!("127.0.0.1:{port}"), "--metrics-addr", &format!("127.0.0.1:{metrics}")])
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let me = Self { child, port, metrics, log };
        let until = Instant::now() + Duration::from_secs(60);
        for p in [port, metrics] {
            let addr = SocketAddr::from(([127, 0, 0, 1], p));
            while TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
                assert!(Instant::now() < until, "fusion did not listen on {p}: {}", me.log_text());
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        me
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The value of the metric line starting with `series`, 0 when absent.
    fn metric(&self, series: &str) -> f64 {
        let mut s = TcpStream::connect(("127.0.0.1", self.metrics)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        write!(s, "GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).unwrap();
        text.lines()
            .filter(|l| !l.starts_with('#'))
            .find_map(|l| l.strip_prefix(series).and_then(|rest| rest.trim().parse::<f64>().ok()))
            .unwrap_or(0.0)
    }

    /// `kill -9`.
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Fusion {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A bearer token for `identity`, and its token-file line.
fn token(identity: &str) -> (String, String) {
    let token: String = (0..32).map(|i| format!("{:02x}", (i * 37 + identity.len() * 11) % 251)).collect();
    let line = format!("{identity} stream,read {}", capsule_service::auth::token_hash_line(&token));
    (token, line)
}

fn fusion_args(models: &Path, resume_dir: &Path, tokens: &Path, pre: &str, mag: &str) -> Vec<String> {
    [
        "--preprocess-addr",
        pre,
        "--magloc-addr",
        mag,
        "--models-dir",
        &models.display().to_string(),
        "--data-dir",
        &resume_dir.join("../data").display().to_string(),
        "--store-url",
        "none",
        "--resume-dir",
        &resume_dir.display().to_string(),
        "--auth-tokens",
        &tokens.display().to_string(),
        "--models-poll-ms",
        "0",
    ]
    .iter()
    .map(|s| (*s).to_string())
    .collect()
}

/// An open `Localize` stream: the input sender, the answers collected so far (in the
/// background), and the response metadata.
struct Stream {
    tx: Option<mpsc::Sender<v1::SessionInput>>,
    answers: Arc<Mutex<Vec<v1::PoseEstimate>>>,
    reader: tokio::task::JoinHandle<Result<(), tonic::Status>>,
    metadata: tonic::metadata::MetadataMap,
}

impl Stream {
    fn meta(&self, key: &str) -> Option<String> {
        self.metadata.get(key).and_then(|v| v.to_str().ok()).map(str::to_string)
    }

    async fn send(&self, input: &v1::SessionInput) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(input.clone()).await;
        }
    }

    /// Sends `end` and waits for the stream's end.
    async fn finish(mut self) -> (Result<(), tonic::Status>, Vec<v1::PoseEstimate>) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(v1::SessionInput { input: Some(v1::session_input::Input::End(v1::SessionEnd {})) }).await;
        }
        let status = tokio::time::timeout(Duration::from_secs(120), self.reader).await.unwrap().unwrap();
        let answers = self.answers.lock().unwrap().clone();
        (status, answers)
    }

    fn count(&self) -> usize {
        self.answers.lock().unwrap().iter().filter(|e| e.error.is_none()).count()
    }
}

async fn open(port: u16, start: v1::SessionStart, bearer: &str) -> Result<Stream, tonic::Status> {
    let mut client = FusionClient::connect(url(port))
        .await
        .unwrap()
        .max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES);
    let (tx, rx) = mpsc::channel(8);
    tx.send(v1::SessionInput { input: Some(v1::session_input::Input::Start(start)) }).await.unwrap();
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    request.metadata_mut().insert("authorization", format!("Bearer {bearer}").parse().unwrap());
    let response = tokio::time::timeout(Duration::from_secs(60), client.localize(request)).await.unwrap()?;
    let metadata = response.metadata().clone();
    let mut stream = response.into_inner();
    let answers = Arc::new(Mutex::new(Vec::new()));
    let sink = answers.clone();
    let reader = tokio::spawn(async move {
        loop {
            match stream.message().await {
                Ok(Some(e)) => sink.lock().unwrap().push(e),
                Ok(None) => return Ok(()),
                Err(status) => return Err(status),
            }
        }
    });
    Ok(Stream { tx: Some(tx), answers, reader, metadata })
}

fn resume_start(token: &str) -> v1::SessionStart {
    v1::SessionStart { resume_token: token.to_string(), ..Default::default() }
}

/// Poses by sequence (keyframe estimates with a pose).
fn poses(answers: &[v1::PoseEstimate]) -> BTreeMap<u64, [f64; 7]> {
    answers
        .iter()
        .filter(|e| e.error.is_none())
        .filter_map(|e| {
            let p = e.pose.as_ref()?;
            let (t, q) = (p.position_m?, p.orientation?);
            Some((e.sequence, [t.x, t.y, t.z, q.w, q.x, q.y, q.z]))
        })
        .collect()
}

fn largest_difference(a: &[f64; 7], b: &[f64; 7]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Waits until `done` holds (polled), at most `limit`.
async fn eventually(limit: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + limit;
    while !done() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn snapshots(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "snap"))
        .collect();
    v.sort();
    v
}

fn refused(r: Result<Stream, tonic::Status>) -> tonic::Status {
    match r {
        Ok(_) => panic!("the resume was accepted"),
        Err(s) => s,
    }
}

/// The cluster of one test: preprocess and magloc (in-process), and the fusion replica
/// serving now.
struct Cluster {
    dir: PathBuf,
    resume_dir: PathBuf,
    tokens: PathBuf,
    pre: String,
    mag: String,
    fusion: Fusion,
}

impl Cluster {
    fn fusion_with(&self, models: &Path) -> Fusion {
        Fusion::start(&self.dir, &fusion_args(models, &self.resume_dir, &self.tokens, &self.pre, &self.mag))
    }
}

/// The session: the synthetic one of the chain tests, from its true initial pose.
fn session(model: &str) -> (v1::SessionStart, Vec<v1::SessionInput>) {
    let s = Synthetic::default();
    let mut start = s.start(&format!("resume-{model}"));
    start.model_version = model.to_string();
    start.initial_pose = Some(capsule_record::pose_to_proto(0, &s.camera_pose(0.0)));
    (start, s.inputs(FRAMES))
}

/// How the snapshot is resumed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Snapshot {
    /// As written.
    AsWritten,
    /// Without the magnetic localizer's checkpoint, as a build before it wrote them: the
    /// resumed `Track` stream replays the anchor sample and relearns its self-calibration.
    WithoutMagneticState,
    /// With the checkpoint damaged (one byte changed): the localizer refuses it, and the
    /// resumed `Track` stream falls back to the anchor sample, said once in-band.
    DamagedMagneticState,
}

/// One model's case: an uninterrupted run, then the same session interrupted by `kill -9` of
/// fusion halfway and resumed on a new replica; returns (uninterrupted, resumed) poses and the
/// resumed stream's answers.
#[allow(clippy::type_complexity)]
async fn kill_and_resume(
    cluster: &mut Cluster,
    model: &str,
    alice: &str,
    bob: &str,
    snapshot: Snapshot,
) -> (BTreeMap<u64, [f64; 7]>, BTreeMap<u64, [f64; 7]>, Vec<v1::PoseEstimate>) {
    let (start, inputs) = session(model);

    // Uninterrupted.
    let s = open(cluster.fusion.port, start.clone(), alice).await.unwrap();
    for i in &inputs {
        s.send(i).await;
    }
    let (status, reference) = s.finish().await;
    assert!(status.is_ok(), "{model}: {status:?}");
    let reference = poses(&reference);
    assert!(reference.len() >= 8, "{model}: only {} poses", reference.len());
    assert!(snapshots(&cluster.resume_dir).is_empty(), "a clean end removes the snapshot");

    // Halfway, then kill -9.
    let s = open(cluster.fusion.port, start, alice).await.unwrap();
    let token = s.meta("capsule-resume-token").expect("a resume token in the response metadata");
    assert_eq!(token.len(), 32);
    let half = inputs.len() / 2;
    for i in &inputs[..half] {
        s.send(i).await;
    }
    let resume_dir = cluster.resume_dir.clone();
    eventually(Duration::from_secs(60), "poses and a snapshot", || {
        s.count() >= reference.len() / 4 && !snapshots(&resume_dir).is_empty()
    })
    .await;
    // Let the keyframes sent so far be answered (and snapshotted) before the kill.
    tokio::time::sleep(Duration::from_millis(500)).await;
    cluster.fusion.kill();
    let Stream { answers, reader, .. } = s;
    let status = tokio::time::timeout(Duration::from_secs(30), reader).await.unwrap().unwrap();
    assert!(status.is_err(), "{model}: the killed replica's stream must fail");
    let before = answers.lock().unwrap().clone();
    // Every snapshot of a session with a magnetic stream carries its checkpoint.
    let files = snapshots(&cluster.resume_dir);
    assert_eq!(files.len(), 1, "{files:?}");
    let mut snap = capsule_fusion_service::resume::decode(&std::fs::read(&files[0]).unwrap()).unwrap();
    assert!(!snap.magnetic_state.is_empty(), "{model}: the snapshot carries the magnetic stream's checkpoint");
    match snapshot {
        Snapshot::AsWritten => {}
        Snapshot::WithoutMagneticState => snap.magnetic_state.clear(),
        Snapshot::DamagedMagneticState => {
            let middle = snap.magnetic_state.len() / 2;
            snap.magnetic_state[middle] ^= 0x5a;
        }
    }
    if snapshot != Snapshot::AsWritten {
        std::fs::write(&files[0], capsule_fusion_service::resume::encode(&snap)).unwrap();
    }

    // A new replica sharing the resume directory.
    cluster.fusion = cluster.fusion_with(&models_dir());
    let port = cluster.fusion.port;
    let denied = refused(open(port, resume_start(&token), bob).await);
    assert_eq!(denied.code(), Code::PermissionDenied, "{denied:?}");
    let s = open(port, resume_start(&token), alice).await.unwrap();
    let after_frame: u64 = s.meta("capsule-resumed-after-frame").expect("the resume point").parse().unwrap();
    let after_sample: Option<u64> = s.meta("capsule-resumed-after-sample").map(|v| v.parse().unwrap());
    assert_eq!(s.meta("capsule-resume-token").as_deref(), Some(token.as_str()));
    let twice = refused(open(port, resume_start(&token), alice).await);
    assert_eq!(twice.code(), Code::AlreadyExists, "{twice:?}");
    // Everything again: the service ignores what is at or before the resume point.
    for i in &inputs {
        s.send(i).await;
    }
    let (status, after) = s.finish().await;
    assert!(status.is_ok(), "{model}: {status:?}");
    println!(
        "{model}: {} poses before the kill, resumed after frame {after_frame} (sample {after_sample:?}), {} answers \
         after",
        poses(&before).len(),
        after.len()
    );
    // The trajectory: what the client had, completed by the resumed stream (which repeats the
    // answers up to the resume point and recomputes those after it).
    let mut combined = poses(&before);
    for (seq, p) in poses(&after) {
        if let Some(had) = combined.get(&seq) {
            assert!(largest_difference(had, &p) <= TOLERANCE, "{model}: frame {seq} answered twice differently");
        }
        combined.insert(seq, p);
    }
    assert!(snapshots(&cluster.resume_dir).is_empty(), "a clean end removes the snapshot");
    (reference, combined, after)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_killed_with_its_fusion_replica_resumes_on_another_exactly() {
    let dir = scratch("resume");
    let resume_dir = dir.join("resume");
    let empty_models = dir.join("no-models");
    std::fs::create_dir_all(&empty_models).unwrap();
    let (alice, alice_line) = token("alice");
    let (bob, bob_line) = token("bob");
    let tokens = dir.join("tokens.txt");
    std::fs::write(&tokens, format!("{alice_line}\n{bob_line}\n")).unwrap();
    let pre =
        capsule_preprocess_service::serve(capsule_preprocess_service::Config::for_tests(), std::future::pending())
            .await
            .unwrap();
    // The magnetic localizer's online self-calibration (its default) is state of the magloc
    // stream: each snapshot carries a checkpoint of it, so the resumed stream continues it
    // exactly. The exact cases run against the default localizer, and once against one without
    // the calibration (a checkpoint of just the tracker's prior and the sample order).
    let mag = capsule_magloc_service::serve(capsule_magloc_service::Config::for_tests(), std::future::pending())
        .await
        .unwrap();
    let mut uncalibrated = capsule_magloc_service::Config::for_tests();
    uncalibrated.solver.self_calibrate = false;
    let uncalibrated_mag = capsule_magloc_service::serve(uncalibrated, std::future::pending()).await.unwrap();
    let (pre_url, mag_url) = (format!("http://{}", pre.local_addr()), format!("http://{}", mag.local_addr()));
    let fusion = Fusion::start(&dir, &fusion_args(&models_dir(), &resume_dir, &tokens, &pre_url, &mag_url));
    let mut cluster =
        Cluster { dir: dir.clone(), resume_dir: resume_dir.clone(), tokens, pre: pre_url, mag: mag_url, fusion };
    // Exact models, with the localizer's self-calibration on.
    for model in [NETWORK, KALMAN] {
        let (reference, combined, _) = kill_and_resume(&mut cluster, model, &alice, &bob, Snapshot::AsWritten).await;
        assert_eq!(
            combined.keys().collect::<Vec<_>>(),
            reference.keys().collect::<Vec<_>>(),
            "{model}: the resumed trajectory has the uninterrupted run's keyframes"
        );
        let worst = reference.iter().map(|(k, p)| largest_difference(p, &combined[k])).fold(0.0, f64::max);
        println!(
            "{model} with the localizer's self-calibration: {} poses, largest difference to the uninterrupted run \
             {worst:.3e}",
            reference.len()
        );
        assert!(worst <= TOLERANCE, "{model}: the resumed trajectory differs by {worst:e}");
    }
    // The network against a localizer without the self-calibration.
    let calibrated_mag = std::mem::replace(&mut cluster.mag, format!("http://{}", uncalibrated_mag.local_addr()));
    cluster.fusion.kill();
    cluster.fusion = cluster.fusion_with(&models_dir());
    let (reference, combined, _) = kill_and_resume(&mut cluster, NETWORK, &alice, &bob, Snapshot::AsWritten).await;
    assert_eq!(combined.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
    let worst = reference.iter().map(|(k, p)| largest_difference(p, &combined[k])).fold(0.0, f64::max);
    println!("{NETWORK} without the self-calibration: largest difference {worst:.3e}");
    assert!(worst <= TOLERANCE, "{NETWORK}: the resumed trajectory differs by {worst:e}");
    cluster.mag = calibrated_mag;
    cluster.fusion.kill();
    cluster.fusion = cluster.fusion_with(&models_dir());

    // ekf-vo: its filter restarts at the snapshot's estimate; said once in-band.
    // A snapshot without the magnetic checkpoint (an older build's) still resumes, replaying
    // the anchor sample: close, not exact (the self-calibration starts again).
    let (reference, combined, _) =
        kill_and_resume(&mut cluster, NETWORK, &alice, &bob, Snapshot::WithoutMagneticState).await;
    assert_eq!(combined.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
    let worst = reference.iter().map(|(k, p)| largest_difference(p, &combined[k])).fold(0.0, f64::max);
    println!("{NETWORK} from a snapshot without the magnetic checkpoint: largest difference {worst:.3e}");
    assert!(worst < 1e-2, "{NETWORK}: from an older snapshot the resumed trajectory drifts by {worst:e}");
    // A damaged checkpoint is refused by the localizer; the session still resumes, from the
    // anchor sample, and the client is told why once.
    let (reference, combined, after) =
        kill_and_resume(&mut cluster, NETWORK, &alice, &bob, Snapshot::DamagedMagneticState).await;
    let notices = after
        .iter()
        .filter(|e| {
            e.error.as_ref().is_some_and(|x| x.message.contains("magnetic localizer refused the snapshot's state"))
        })
        .count();
    assert_eq!(notices, 1, "{after:?}");
    assert_eq!(combined.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
    let worst = reference.iter().map(|(k, p)| largest_difference(p, &combined[k])).fold(0.0, f64::max);
    println!("{NETWORK} from a snapshot with a damaged magnetic checkpoint: largest difference {worst:.3e}");
    assert!(worst < 1e-2, "{NETWORK}: from a refused checkpoint the resumed trajectory drifts by {worst:e}");

    let (reference, combined, after) = kill_and_resume(&mut cluster, EKF_VO, &alice, &bob, Snapshot::AsWritten).await;
    let notices = after
        .iter()
        .filter(|e| e.error.as_ref().is_some_and(|x| x.message.contains("filter restarts at the snapshot")))
        .count();
    assert_eq!(notices, 1, "{after:?}");
    assert_eq!(combined.keys().collect::<Vec<_>>(), reference.keys().collect::<Vec<_>>());
    let worst = reference.iter().map(|(k, p)| largest_difference(p, &combined[k])).fold(0.0, f64::max);
    println!("{EKF_VO}: largest difference to the uninterrupted run {worst:.3e} (approximate by design)");

    // Refusals.
    let port = cluster.fusion.port;
    let malformed = refused(open(port, resume_start("not-a-token"), &alice).await);
    assert_eq!(malformed.code(), Code::InvalidArgument, "{malformed:?}");
    let unknown = refused(open(port, resume_start(&"ab".repeat(16)), &alice).await);
    assert_eq!(unknown.code(), Code::NotFound, "{unknown:?}");
    assert!(unknown.message().contains("start a new session"), "{unknown:?}");
    // A session whose client goes away keeps its snapshot.
    let (start, inputs) = session(NETWORK);
    let s = open(port, start, &alice).await.unwrap();
    let token = s.meta("capsule-resume-token").unwrap();
    for i in &inputs[..inputs.len() / 2] {
        s.send(i).await;
    }
    eventually(Duration::from_secs(60), "a snapshot", || s.count() >= 3 && !snapshots(&resume_dir).is_empty()).await;
    // Gone: the call cancelled (a closed request stream would be a clean end).
    let Stream { tx, reader, .. } = s;
    reader.abort();
    let _ = reader.await;
    drop(tx);
    eventually(Duration::from_secs(30), "the dropped session's end", || {
        cluster.fusion.metric("fusion_sessions_active") == 0.0
    })
    .await;
    let kept = snapshots(&resume_dir);
    assert_eq!(kept.len(), 1, "{kept:?}");
    // A replica without the session's model.
    let bare = cluster.fusion_with(&empty_models);
    let missing = refused(open(bare.port, resume_start(&token), &alice).await);
    assert_eq!(missing.code(), Code::FailedPrecondition, "{missing:?}");
    assert!(missing.message().contains(NETWORK), "{missing:?}");
    drop(bare);
    // A replica without a resume directory: no token, and a resume is refused.
    let args = fusion_args(&models_dir(), &resume_dir, &cluster.tokens, &cluster.pre, &cluster.mag);
    let keep = args.iter().position(|a| a == "--resume-dir").unwrap();
    let args: Vec<String> =
        args.iter().enumerate().filter(|(i, _)| *i != keep && *i != keep + 1).map(|(_, a)| a.clone()).collect();
    let off = Fusion::start(&dir, &args);
    let disabled = refused(open(off.port, resume_start(&token), &alice).await);
    assert_eq!(disabled.code(), Code::FailedPrecondition, "{disabled:?}");
    assert!(disabled.message().contains("--resume-dir"), "{disabled:?}");
    let (start, _) = session(KALMAN);
    let s = open(off.port, start, &alice).await.unwrap();
    assert!(s.meta("capsule-resume-token").is_none());
    let (status, _) = s.finish().await;
    assert!(status.is_ok(), "{status:?}");
    drop(off);
    // Corrupt, then of a newer format.
    let good = std::fs::read(&kept[0]).unwrap();
    let mut bad = good.clone();
    let last = bad.len() - 1;
    bad[last] ^= 0x55;
    std::fs::write(&kept[0], &bad).unwrap();
    let corrupt = refused(open(port, resume_start(&token), &alice).await);
    assert_eq!(corrupt.code(), Code::DataLoss, "{corrupt:?}");
    let mut newer = good.clone();
    newer[8..12].copy_from_slice(&99u32.to_le_bytes());
    std::fs::write(&kept[0], &newer).unwrap();
    let future = refused(open(port, resume_start(&token), &alice).await);
    assert_eq!(future.code(), Code::FailedPrecondition, "{future:?}");
    assert!(future.message().contains("format version 99"), "{future:?}");
    // Intact again: it resumes, and a clean end removes it.
    std::fs::write(&kept[0], &good).unwrap();
    let s = open(port, resume_start(&token), &alice).await.unwrap();
    for i in &inputs {
        s.send(i).await;
    }
    let (status, _) = s.finish().await;
    assert!(status.is_ok(), "{status:?}");
    assert!(snapshots(&resume_dir).is_empty());
    let written = cluster.fusion.metric("fusion_resume_snapshots_total");
    let bytes = cluster.fusion.metric("fusion_resume_snapshot_bytes_total");
    let resumed = cluster.fusion.metric("fusion_sessions_resumed_total");
    println!(
        "metrics of the last replica: {written} snapshots, {bytes} bytes ({:.0} bytes each), {resumed} resumed",
        bytes / written.max(1.0)
    );
    assert!(written > 0.0 && resumed >= 2.0, "{written} {resumed}");
    drop(cluster);
    let _ = std::fs::remove_dir_all(&dir);
}
