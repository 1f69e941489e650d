//! What the tests share: the model bundles, one short simulated session (rendered once per
//! test process), a cluster started on loopback, and raw access to `Fusion.Localize`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use capsule_cluster::client;
use capsule_cluster::models::{self, Bundles};
use capsule_cluster::{Cluster, ClusterConfig, RecordedSession};
use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_sim::SessionSpec;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// The bundles the tests run: the repository's trained defaults when `models/` has them, else
/// random-weights bundles of the same sizes (the plumbing runs the same; the errors mean nothing).
#[derive(Debug)]
pub struct Models {
    pub dir: PathBuf,
    pub bundles: Bundles,
    /// Whether these are the trained defaults from `models/`.
    pub trained: bool,
}

pub fn models() -> &'static Models {
    static MODELS: OnceLock<Models> = OnceLock::new();
    MODELS.get_or_init(|| {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        match models::find(&repo).expect("the models/ registry is readable") {
            (Some(bundles), _) => Models { dir: repo, bundles, trained: true },
            (None, _) => {
                let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("capsule-it-random-models");
                let bundles = models::write_random(&dir, 1).expect("random bundles are written");
                Models { dir, bundles, trained: false }
            }
        }
    })
}

/// Seconds of the shared simulated session.
pub const CLIP_SECONDS: f64 = 3.0;

/// Stomach 4 (the data set's test split), camera 1, seed 4242, 100 Hz Hall samples: rendered
/// on 2 threads.
fn held_out(trajectory: u32, seconds: f64, name: &str) -> RecordedSession {
    let spec = SessionSpec {
        stomach: 4,
        camera: 1,
        trajectory,
        seconds,
        seed: 4242,
        frame_rate_hz: None,
        hall_rate_hz: 100.0,
    };
    RecordedSession::simulate(spec, name, 2, &mut || {}).expect("the simulator runs")
}

/// A held-out session, short, with the fastest motion (level 6) so that it has several
/// keyframes. Rendered once per test process; call it off the async workers.
pub fn clip() -> &'static RecordedSession {
    static CLIP: OnceLock<RecordedSession> = OnceLock::new();
    CLIP.get_or_init(|| held_out(6, CLIP_SECONDS, "it-clip"))
}

/// [`clip`] from an async test.
pub async fn clip_async() -> &'static RecordedSession {
    tokio::task::spawn_blocking(clip).await.expect("the renderer does not panic")
}

/// The `capsule demo` session: its defaults (the held-out stomach and camera, trajectory level
/// 4, 15 s, seed 4242). Rendered once per test process; call it off the async workers.
pub fn demo_session() -> &'static RecordedSession {
    static DEMO: OnceLock<RecordedSession> = OnceLock::new();
    DEMO.get_or_init(|| held_out(4, 15.0, "it-demo"))
}

/// [`demo_session`] from an async test.
pub async fn demo_session_async() -> &'static RecordedSession {
    tokio::task::spawn_blocking(demo_session).await.expect("the renderer does not panic")
}

/// A cluster on loopback serving [`models`], adjusted by `tweak`.
pub async fn cluster(tweak: impl FnOnce(&mut ClusterConfig)) -> Cluster {
    let m = models();
    let mut config =
        ClusterConfig::loopback(m.dir.clone(), Path::new(env!("CARGO_TARGET_TMPDIR")).join("it-recordings"));
    tweak(&mut config);
    Cluster::start(&config).await.expect("the cluster starts and reports SERVING")
}

pub async fn fusion_client(cluster: &Cluster) -> FusionClient<Channel> {
    let channel = client::connect(&cluster.fusion_url()).await.expect("fusion accepts connections");
    FusionClient::new(channel)
        .max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
}

/// The `start` message for [`clip`] with `model_version`, from the true initial pose.
pub fn start(clip: &RecordedSession, id: &str, model_version: &str) -> v1::SessionStart {
    let first = clip.frames().next().expect("the clip has frames");
    clip.start_message(id, model_version, clip.truth_at(first.timestamp_ns).as_ref(), false)
}

pub fn msg_start(s: v1::SessionStart) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::Start(s)) }
}

pub fn msg_frame(f: v1::Frame) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::Frame(f)) }
}

pub fn msg_hall(h: v1::HallSample) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::HallSample(h)) }
}

pub fn msg_end() -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::End(v1::SessionEnd {})) }
}

/// Sends exactly `messages` (then closes the request stream) and collects every estimate and
/// how the stream ended.
pub async fn exchange(
    client: &mut FusionClient<Channel>,
    messages: Vec<v1::SessionInput>,
) -> (Vec<v1::PoseEstimate>, Result<(), tonic::Status>) {
    let (tx, rx) = mpsc::channel(4);
    let producer = tokio::spawn(async move {
        for m in messages {
            if tx.send(m).await.is_err() {
                return;
            }
        }
    });
    let mut estimates = Vec::new();
    let status = match client.localize(ReceiverStream::new(rx)).await {
        Err(s) => Err(s),
        Ok(response) => {
            let mut stream = response.into_inner();
            loop {
                match stream.message().await {
                    Ok(Some(e)) => estimates.push(e),
                    Ok(None) => break Ok(()),
                    Err(s) => break Err(s),
                }
            }
        }
    };
    producer.abort();
    (estimates, status)
}

/// The keyframe threshold the fusion bundle was trained with (its manifest's
/// `training.hyperparameters.keyframe_threshold_px`), which fusion passes to preprocess.
fn trained_keyframe_threshold() -> Option<f64> {
    let m = models();
    let manifest = capsule_model::Manifest::read(&m.dir.join(&m.bundles.fusion)).expect("the fusion bundle's manifest");
    manifest.training.hyperparameters.get("keyframe_threshold_px").and_then(|v| v.as_f64())
}

/// The keyframes the preprocessing service picks among `frames`, with the settings fusion
/// gives it for the default network (80 x 60 flow, 1024 bins, the model's keyframe threshold).
pub async fn preprocess_keyframes(cluster: &Cluster, frames: Vec<v1::Frame>) -> Vec<u64> {
    use capsule_proto::v1::preprocess_client::PreprocessClient;
    let channel = client::connect(&cluster.preprocess_url()).await.expect("preprocess accepts connections");
    let mut pre = PreprocessClient::new(channel).max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES);
    let (tx, rx) = mpsc::channel(4);
    let config = v1::PreprocessConfig {
        output_width: Some(80),
        output_height: Some(60),
        bins: Some(1024),
        keyframe_threshold_px: trained_keyframe_threshold(),
        ..Default::default()
    };
    tokio::spawn(async move {
        let _ = tx.send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(config)) }).await;
        for f in frames {
            if tx.send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(f)) }).await.is_err() {
                return;
            }
        }
    });
    let mut stream = pre.process(ReceiverStream::new(rx)).await.expect("Process opens").into_inner();
    let mut keyframes = Vec::new();
    while let Some(features) = stream.message().await.expect("Process streams") {
        assert!(features.error.is_none(), "a clean frame was rejected: {:?}", features.error);
        if features.is_keyframe {
            keyframes.push(features.sequence);
        }
    }
    keyframes
}
