//! The live view (`--foxglove-addr`): the Foxglove SDK's WebSocket server, so a clinician's
//! Foxglove app (Open connection -> Foxglove WebSocket -> `ws://HOST:PORT`) follows every
//! running session as it opens a recording.
//!
//! Each session publishes, under `/sessions/<session_id>` (the session id only: never a patient
//! or procedure identifier), the recordings' topics with the recordings' schemas and frame ids
//! (`capsule_record`), plus what a live 3-D panel needs:
//!
//! | topic (after the prefix) | schema | what |
//! | --- | --- | --- |
//! | `/camera/image` | `foxglove.CompressedImage` | JPEG/PNG frames as received; `frame_id` `camera` |
//! | `/camera/image_raw` | `foxglove.RawImage` | raw frames (rgb8/mono8) as received |
//! | `/estimate/pose` | `capsule.v1.PoseEstimate` | every estimate sent to the client (no in-band errors) |
//! | `/estimate/camera` | `foxglove.PoseInFrame` | the estimated camera pose, camera -> world; `frame_id` `world` |
//! | `/tf` | `foxglove.FrameTransform` | the same pose as the transform `world` -> `capsule/<session_id>` |
//! | `/magnet/fit` | `foxglove.PoseInFrame` | each magnetic fit not rejected: magnet -> world (moment along +z) |
//!
//! Log times are the session's own timestamps (ns on its clock), as in the recordings. The
//! channels are advertised when the session starts and unadvertised when it ends; a second
//! running session with the same id gets `/sessions/<session_id>~N`.
//!
//! Never blocking: logging on a channel no client subscribed to costs a check of its (empty)
//! sink list, nothing is encoded (`foxglove::Channel::log`); a subscribed client's messages go to
//! its own bounded queue (`--foxglove-backlog`), from which the server's task writes to the
//! socket, and a client falling behind loses the oldest ones (the SDK's `message_backlog_size`).
//! The session never waits for a live-view client.

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};

use capsule_geometry::Pose;
use capsule_proto::v1;
use capsule_service::metrics::Gauge;
use foxglove::messages::{CompressedImage, FrameTransform, PoseInFrame, Quaternion, RawImage, Timestamp, Vector3};
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema, WebSocketServerHandle};
use prost::Message as _;

/// The topic prefix of every session.
pub const SESSION_PREFIX: &str = "/sessions/";

/// The live-view addresses of the fusion servers of this process, by their gRPC address (for
/// [`crate::live_view_addr`]).
static BOUND: Mutex<Option<HashMap<SocketAddr, SocketAddr>>> = Mutex::new(None);

pub(crate) fn register(grpc: SocketAddr, live: SocketAddr) {
    BOUND.lock().unwrap_or_else(PoisonError::into_inner).get_or_insert_with(HashMap::new).insert(grpc, live);
}

pub(crate) fn unregister(grpc: SocketAddr) {
    if let Some(m) = BOUND.lock().unwrap_or_else(PoisonError::into_inner).as_mut() {
        m.remove(&grpc);
    }
}

pub(crate) fn lookup(grpc: SocketAddr) -> Option<SocketAddr> {
    BOUND.lock().unwrap_or_else(PoisonError::into_inner).as_ref().and_then(|m| m.get(&grpc).copied())
}

/// Counts connected clients into a gauge.
struct ClientGauge(Gauge);

impl foxglove::websocket::ServerListener for ClientGauge {
    fn on_client_connect(&self) {
        self.0.add(1);
    }
    fn on_client_disconnect(&self) {
        self.0.add(-1);
    }
}

/// The running live-view server, with its own `foxglove::Context` (not the process's default:
/// several servers in one process never mix their channels).
pub struct LiveView {
    context: Arc<Context>,
    addr: SocketAddr,
    handle: Mutex<Option<WebSocketServerHandle>>,
    /// Topic prefixes of the running sessions.
    prefixes: Mutex<HashSet<String>>,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl LiveView {
    /// Binds `addr` (port 0: a free one) and serves; `clients` counts the connected clients.
    /// Must be called inside a tokio runtime (the server's tasks run on it).
    pub async fn start(addr: SocketAddr, backlog: usize, clients: Gauge) -> Result<Arc<Self>, String> {
        let context = Context::new();
        // (The SDK binds `host:port` as text: an IPv6 host goes in brackets.)
        let host = match addr.ip() {
            std::net::IpAddr::V4(ip) => ip.to_string(),
            std::net::IpAddr::V6(ip) => format!("[{ip}]"),
        };
        let handle = context
            .websocket_server()
            .name(concat!("capsule-fusion ", env!("CARGO_PKG_VERSION")))
            .bind(host, addr.port())
            .message_backlog_size(backlog.max(1))
            .listener(Arc::new(ClientGauge(clients)))
            .start()
            .await
            .map_err(|e| format!("--foxglove-addr {addr}: the live view cannot start: {e}"))?;
        let bound = SocketAddr::new(addr.ip(), handle.port());
        Ok(Arc::new(Self {
            context,
            addr: bound,
            handle: Mutex::new(Some(handle)),
            prefixes: Mutex::new(HashSet::new()),
        }))
    }

    /// The address the server listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops the server (its clients are disconnected); sessions still running publish to no one.
    pub async fn stop(&self) {
        let handle = self.handle.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(h) = handle {
            h.stop().wait().await;
        }
    }

    /// Advertises a starting session's channels; dropping the returned value unadvertises them.
    pub fn session(self: &Arc<Self>, session_id: &str) -> LiveSession {
        let prefix = {
            let mut taken = self.prefixes.lock().unwrap_or_else(PoisonError::into_inner);
            let mut prefix = format!("{SESSION_PREFIX}{session_id}");
            let mut n = 1;
            while taken.contains(&prefix) {
                n += 1;
                prefix = format!("{SESSION_PREFIX}{session_id}~{n}");
            }
            taken.insert(prefix.clone());
            prefix
        };
        let ctx = &self.context;
        let topic = |suffix: &str| format!("{prefix}{suffix}");
        let estimate = ctx
            .channel_builder(topic(capsule_record::TOPIC_ESTIMATE))
            .message_encoding("protobuf")
            .schema(Schema::new("capsule.v1.PoseEstimate", "protobuf", capsule_proto::FILE_DESCRIPTOR_SET))
            .build_raw();
        let estimate = match estimate {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!(error = %e, "the live view's estimate channel could not be made");
                None
            }
        };
        LiveSession {
            image: ctx.channel_builder(topic(capsule_record::TOPIC_IMAGE)).build(),
            image_raw: ctx.channel_builder(topic(capsule_record::TOPIC_IMAGE_RAW)).build(),
            estimate,
            estimate_camera: ctx.channel_builder(topic(capsule_record::TOPIC_ESTIMATE_CAMERA)).build(),
            transform: ctx.channel_builder(topic(TOPIC_TF)).build(),
            magnetic: ctx.channel_builder(topic(TOPIC_MAGNET_FIT)).build(),
            child_frame: format!("capsule/{session_id}"),
            prefix,
            view: self.clone(),
        }
    }
}

/// The transforms topic (after the session's prefix).
pub const TOPIC_TF: &str = "/tf";
/// The magnetic fits' topic (after the session's prefix).
pub const TOPIC_MAGNET_FIT: &str = "/magnet/fit";

/// One running session's channels.
pub struct LiveSession {
    view: Arc<LiveView>,
    prefix: String,
    child_frame: String,
    image: Channel<CompressedImage>,
    image_raw: Channel<RawImage>,
    estimate: Option<Arc<RawChannel>>,
    estimate_camera: Channel<PoseInFrame>,
    transform: Channel<FrameTransform>,
    magnetic: Channel<PoseInFrame>,
}

impl std::fmt::Debug for LiveSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveSession").field("prefix", &self.prefix).finish_non_exhaustive()
    }
}

fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

fn vector(t: &nalgebra::Vector3<f64>) -> Vector3 {
    Vector3 { x: t.x, y: t.y, z: t.z }
}

fn quaternion(q: &nalgebra::UnitQuaternion<f64>) -> Quaternion {
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

fn pose_in_world(ts: u64, pose: &Pose) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(timestamp(ts)),
        frame_id: "world".into(),
        pose: Some(foxglove::messages::Pose {
            position: Some(vector(&pose.translation.vector)),
            orientation: Some(quaternion(&pose.rotation)),
        }),
    }
}

impl LiveSession {
    /// The session's topic prefix (`/sessions/<session_id>`).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// A frame as received (before any check: what the camera sent). Raw frames whose size
    /// does not match their encoding, and frames of no known encoding, are not shown.
    pub fn frame(&self, frame: &v1::Frame) {
        let encoding = v1::FrameEncoding::try_from(frame.encoding).unwrap_or(v1::FrameEncoding::Unspecified);
        let meta = PartialMetadata::with_log_time(frame.timestamp_ns);
        match encoding {
            v1::FrameEncoding::Jpeg | v1::FrameEncoding::Png if self.image.has_sinks() => {
                let format = if encoding == v1::FrameEncoding::Jpeg { "jpeg" } else { "png" };
                let msg = CompressedImage {
                    timestamp: Some(timestamp(frame.timestamp_ns)),
                    frame_id: "camera".into(),
                    data: frame.data.clone().into(),
                    format: format.into(),
                };
                self.image.log_with_meta(&msg, meta);
            }
            v1::FrameEncoding::RawRgb8 | v1::FrameEncoding::RawGray8 if self.image_raw.has_sinks() => {
                let (enc, bpp) = if encoding == v1::FrameEncoding::RawRgb8 { ("rgb8", 3u32) } else { ("mono8", 1) };
                let step = frame.width.saturating_mul(bpp);
                if frame.width == 0 || (step as usize).checked_mul(frame.height as usize) != Some(frame.data.len()) {
                    return;
                }
                let msg = RawImage {
                    timestamp: Some(timestamp(frame.timestamp_ns)),
                    frame_id: "camera".into(),
                    width: frame.width,
                    height: frame.height,
                    encoding: enc.into(),
                    step,
                    data: frame.data.clone().into(),
                };
                self.image_raw.log_with_meta(&msg, meta);
            }
            _ => {}
        }
    }

    /// An estimate sent to the client (in-band errors are not shown).
    pub fn estimate(&self, e: &v1::PoseEstimate) {
        if e.error.is_some() {
            return;
        }
        let ts = e.timestamp_ns;
        if let Some(c) = &self.estimate
            && c.has_sinks()
        {
            c.log_with_meta(&e.encode_to_vec(), PartialMetadata::with_log_time(ts));
        }
        if !self.estimate_camera.has_sinks() && !self.transform.has_sinks() {
            return;
        }
        let Some(pose) = e.pose.as_ref().and_then(capsule_record::pose_from_proto) else { return };
        self.estimate_camera.log_with_meta(&pose_in_world(ts, &pose), PartialMetadata::with_log_time(ts));
        if self.transform.has_sinks() {
            let tf = FrameTransform {
                timestamp: Some(timestamp(ts)),
                parent_frame_id: "world".into(),
                child_frame_id: self.child_frame.clone(),
                translation: Some(vector(&pose.translation.vector)),
                rotation: Some(quaternion(&pose.rotation)),
            };
            self.transform.log_with_meta(&tf, PartialMetadata::with_log_time(ts));
        }
    }

    /// A magnetic fit from the magnetic localizer (rejected fits are not shown).
    pub fn magnetic(&self, m: &v1::MagneticPose) {
        if !self.magnetic.has_sinks() || m.status == v1::FitStatus::Rejected as i32 {
            return;
        }
        let (Some(p), Some(q)) = (&m.position_m, &m.orientation) else { return };
        let msg = PoseInFrame {
            timestamp: Some(timestamp(m.timestamp_ns)),
            frame_id: "world".into(),
            pose: Some(foxglove::messages::Pose {
                position: Some(Vector3 { x: p.x, y: p.y, z: p.z }),
                orientation: Some(Quaternion { x: q.x, y: q.y, z: q.z, w: q.w }),
            }),
        };
        self.magnetic.log_with_meta(&msg, PartialMetadata::with_log_time(m.timestamp_ns));
    }
}

impl Drop for LiveSession {
    fn drop(&mut self) {
        self.image.close();
        self.image_raw.close();
        if let Some(c) = &self.estimate {
            c.close();
        }
        self.estimate_camera.close();
        self.transform.close();
        self.magnetic.close();
        self.view.prefixes.lock().unwrap_or_else(PoisonError::into_inner).remove(&self.prefix);
    }
}
