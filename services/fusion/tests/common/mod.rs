//! The chain in-process on loopback (preprocess, magloc, fusion on port 0, health-checked),
//! random-weights model bundles made once per test process, and synthetic or simulated
//! sessions as `SessionInput`s.
#![allow(clippy::unwrap_used, dead_code)]

use std::path::PathBuf;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

use capsule_fusion_service::{Config, Models};
use capsule_geometry::Pose;
use capsule_model::{BundleMeta, NetConfig, Normalization, Variant, Weights};
use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_service::ServerHandle;
use capsule_sim::MagneticRig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// A scratch directory under cargo's target tmp dir, unique to this process and call.
pub fn scratch(name: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("fusion-{name}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A registry with a random-weights fusion bundle and a random-weights DVO bundle (default
/// sizes: 80x60 flow, 1024 bins), written once per process.
pub fn registry() -> &'static (PathBuf, String, String) {
    static REGISTRY: OnceLock<(PathBuf, String, String)> = OnceLock::new();
    REGISTRY.get_or_init(|| {
        let dir = scratch("models");
        let mut versions = Vec::new();
        for (variant, seed) in [(Variant::Fusion, 11), (Variant::Dvo, 12)] {
            let weights = Weights::random(NetConfig::default_for(variant), Normalization::default(), seed).unwrap();
            let info = capsule_model::write_bundle(&dir, &weights, BundleMeta::default()).unwrap();
            versions.push(info.version);
        }
        (dir, versions[0].clone(), versions[1].clone())
    })
}

/// The registry's models, loaded once per process (plans are shared across test runtimes).
pub fn models() -> Models {
    static MODELS: OnceLock<Models> = OnceLock::new();
    MODELS
        .get_or_init(|| Models::load(&registry().0, capsule_fusion_service::config::DEFAULT_MAX_BATCH).unwrap())
        .clone()
}

pub fn url(handle: &ServerHandle) -> String {
    format!("http://{}", handle.local_addr())
}

/// Waits until `service` on `handle` answers SERVING (the listener is bound before `serve`
/// returns, so the first check is answered: no sleeping).
pub async fn wait_healthy(handle: &ServerHandle, service: &str) -> Channel {
    let channel = Channel::from_shared(url(handle)).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    let status = health.check(HealthCheckRequest { service: service.to_string() }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);
    channel
}

/// The three services of the chain.
pub struct Chain {
    pub preprocess: Option<ServerHandle>,
    pub magloc: Option<ServerHandle>,
    pub fusion: ServerHandle,
    pub client: FusionClient<Channel>,
    pub data_dir: PathBuf,
}

/// Settings of the three services, before they start.
pub struct ChainConfig {
    pub fusion: Config,
    pub preprocess: capsule_preprocess_service::Config,
    pub magloc: capsule_magloc_service::Config,
}

/// Starts preprocess and magloc, then fusion pointed at them; `adjust` may change any config
/// (fusion's downstream addresses are filled in after it).
pub async fn start_chain(adjust: impl FnOnce(&mut ChainConfig)) -> Chain {
    start_chain_loading(adjust, false).await
}

/// As [`start_chain`]; with `load`, fusion loads its models itself from its `models_dir`
/// (`capsule_fusion_service::serve`, with `default_model`) instead of getting [`models`].
pub async fn start_chain_loading(adjust: impl FnOnce(&mut ChainConfig), load: bool) -> Chain {
    let mut preprocess = capsule_preprocess_service::Config::for_tests();
    // Small synthetic frames move a few pixels per frame: keyframes every few frames.
    preprocess.pipeline.keyframe_threshold_px = 8.0;
    let mut configs = ChainConfig {
        fusion: Config::for_tests("http://unset", "http://unset", registry().0.clone()),
        preprocess,
        magloc: capsule_magloc_service::Config::for_tests(),
    };
    configs.fusion.data_dir = scratch("data");
    adjust(&mut configs);
    let pre = capsule_preprocess_service::serve(configs.preprocess, std::future::pending()).await.unwrap();
    let mag = capsule_magloc_service::serve(configs.magloc, std::future::pending()).await.unwrap();
    wait_healthy(&pre, "capsule.v1.Preprocess").await;
    wait_healthy(&mag, "capsule.v1.MagneticLocalizer").await;
    let mut fusion_config = configs.fusion;
    fusion_config.preprocess_addr = url(&pre);
    fusion_config.magloc_addr = url(&mag);
    let data_dir = fusion_config.data_dir.clone();
    let fusion = if load {
        capsule_fusion_service::serve(fusion_config, std::future::pending()).await.unwrap()
    } else {
        capsule_fusion_service::serve_with_models(fusion_config, models(), std::future::pending()).await.unwrap()
    };
    let channel = wait_healthy(&fusion, "capsule.v1.Fusion").await;
    Chain {
        preprocess: Some(pre),
        magloc: Some(mag),
        fusion,
        client: FusionClient::new(channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20),
        data_dir,
    }
}

impl Chain {
    pub async fn stop(self) {
        self.fusion.shutdown_and_wait().await.unwrap();
        if let Some(p) = self.preprocess {
            p.shutdown_and_wait().await.unwrap();
        }
        if let Some(m) = self.magloc {
            m.shutdown_and_wait().await.unwrap();
        }
    }
}

/// `GET /metrics` of a server.
pub async fn metrics_text(handle: &ServerHandle) -> String {
    let mut tcp = tokio::net::TcpStream::connect(handle.metrics_addr().unwrap()).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    text
}

/// The value of the series `name` (with labels, exactly as rendered) in a metrics text.
pub fn metric(text: &str, name: &str) -> f64 {
    let line = text.lines().find(|l| l.rsplit_once(' ').map(|(n, _)| n) == Some(name));
    line.unwrap_or_else(|| panic!("no series {name} in\n{text}")).rsplit(' ').next().unwrap().parse().unwrap()
}

pub fn start_input(start: v1::SessionStart) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::Start(start)) }
}

pub fn frame_input(frame: v1::Frame) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::Frame(frame)) }
}

pub fn sample_input(sample: v1::HallSample) -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::HallSample(sample)) }
}

pub fn end_input() -> v1::SessionInput {
    v1::SessionInput { input: Some(v1::session_input::Input::End(v1::SessionEnd {})) }
}

/// A small synthetic session: 160x120 grey frames of a texture sliding a few pixels per frame
/// at 30 fps, and the default Hall rig's readings at 100 Hz of a magnet on a slow loop above
/// the array (the camera follows through the hand-eye calibration).
pub struct Synthetic {
    pub rig: MagneticRig,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub shift_px: f32,
}

impl Default for Synthetic {
    fn default() -> Self {
        Self { rig: MagneticRig::default_with_seed(5), width: 160, height: 120, fps: 30.0, shift_px: 3.0 }
    }
}

pub fn texture(w: u32, h: u32, dx: f32) -> Vec<u8> {
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32 - dx, (i / w) as f32);
            (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()) as u8
        })
        .collect()
}

impl Synthetic {
    pub fn camera_pose(&self, t: f64) -> Pose {
        let position = Vector3::new(0.02 * (0.7 * t).cos(), 0.015 * (0.5 * t).sin(), 0.06 + 0.008 * (0.3 * t).sin());
        let rotation = UnitQuaternion::from_euler_angles(0.4 * (0.4 * t).sin(), 0.5 + 0.2 * t.cos(), 0.6 * t);
        let magnet = Pose::from_parts(Translation3::from(position), rotation);
        magnet * self.rig.camera_from_magnet.inverse()
    }

    pub fn camera(&self) -> v1::CameraDescription {
        v1::CameraDescription {
            name: "synthetic".into(),
            width: self.width,
            height: self.height,
            fx_px: 100.0,
            fy_px: 100.0,
            cx_px: f64::from(self.width) / 2.0 - 0.5,
            cy_px: f64::from(self.height) / 2.0 - 0.5,
            frame_rate_hz: self.fps,
            camera_from_magnet: Some(capsule_record::pose_to_proto(0, &self.rig.camera_from_magnet)),
            ..Default::default()
        }
    }

    pub fn start(&self, session_id: &str) -> v1::SessionStart {
        let rig = &self.rig;
        v1::SessionStart {
            session_id: session_id.into(),
            camera: Some(self.camera()),
            sensor_layout: Some(capsule_magloc_service::convert::layout_to_proto(
                &rig.array,
                "hall-8x8",
                Some(rig.background_t),
            )),
            coil_layout: Some(capsule_magloc_service::convert::coils_to_proto(&rig.coils)),
            magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
            ..Default::default()
        }
    }

    pub fn frame_time_ns(&self, k: u64) -> u64 {
        (k as f64 * 1e9 / self.fps).round() as u64
    }

    pub fn frame(&self, k: u64) -> v1::Frame {
        v1::Frame {
            sequence: k,
            timestamp_ns: self.frame_time_ns(k),
            encoding: v1::FrameEncoding::RawGray8 as i32,
            width: self.width,
            height: self.height,
            data: texture(self.width, self.height, k as f32 * self.shift_px),
        }
    }

    pub fn sample_time_ns(&self, j: u64) -> u64 {
        (j as f64 * 1e9 / self.rig.rate_hz).round() as u64 + 500_000
    }

    pub fn sample(&self, j: u64) -> v1::HallSample {
        let ts = self.sample_time_ns(j);
        let t = ts as f64 * 1e-9;
        let reading = self.rig.sample(t, &self.camera_pose(t), j);
        v1::HallSample {
            sequence: j,
            timestamp_ns: ts,
            values_t: reading.values,
            coil_currents_a: reading.currents_a,
            layout: None,
        }
    }

    /// Frames `0..frames` and the samples up to the last frame's time, in timestamp order.
    pub fn inputs(&self, frames: u64) -> Vec<v1::SessionInput> {
        let mut out = Vec::new();
        let mut j = 0;
        for k in 0..frames {
            let t = self.frame_time_ns(k);
            while self.sample_time_ns(j) <= t {
                out.push(sample_input(self.sample(j)));
                j += 1;
            }
            out.push(frame_input(self.frame(k)));
        }
        out
    }
}

/// Every estimate of a finished stream, or the status that ended it.
pub async fn collect(
    stream: &mut tonic::Streaming<v1::PoseEstimate>,
) -> Result<Vec<v1::PoseEstimate>, (tonic::Status, Vec<v1::PoseEstimate>)> {
    let mut out = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(e)) => out.push(e),
            Ok(None) => return Ok(out),
            Err(s) => return Err((s, out)),
        }
    }
}

/// The status a stream of `messages` ends with (from the call or the stream).
pub async fn localize_error(client: &mut FusionClient<Channel>, messages: Vec<v1::SessionInput>) -> tonic::Status {
    match client.localize(tokio_stream::iter(messages)).await {
        Err(status) => status,
        Ok(response) => match collect(&mut response.into_inner()).await {
            Err((status, _)) => status,
            Ok(e) => panic!("the stream ended without an error after {} estimates", e.len()),
        },
    }
}
