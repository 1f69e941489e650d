//! The downstream services (preprocess, magloc): their pools of replicas, and opening a
//! session: its `start` read and checked, its `Process` and `Track` streams (each on the
//! replica with the fewest sessions, see [`crate::balance`]) and its recording.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_proto::v1::preprocess_client::PreprocessClient;
use capsule_service::reload::Reloadable;
use capsule_service::stream;
use prost::Message as _;
use tokio::sync::mpsc;
use tonic::metadata::AsciiMetadataValue;
use tonic::{Status, Streaming};

use super::link::{Anchor, Link, Opener, Restart};
use super::{Inner, Opened, Recording, SessionResume, preprocess_config_for};
use crate::balance::{self, ChannelSettings, Identity, Pool};
use crate::config::Config;
use crate::convert;
use crate::error::FusionError;
use crate::filter::Estimator;
use crate::recorder::{self, Recorder};
use crate::resume::{self, Lease, Snapshot, Token};
use crate::session::SessionCore;

/// The downstream services: a pool of replicas each (see [`crate::balance`]), built from one
/// client TLS identity. The identity is rebuilt when fusion's client certificate, key or CA
/// files change (`--reload-interval-ms`, see [`capsule_service::reload`]): a stream opened
/// after the change connects with the new identity, streams already running keep the channels
/// (and connections) they opened with; a change that does not build (a certificate without its
/// key yet, an unreadable file) is logged and the previous identity stays in force.
#[derive(Debug, Clone)]
pub struct Downstream {
    /// The preprocessing service's replicas.
    pub preprocess: Arc<Pool>,
    /// The magnetic localizer's replicas.
    pub magloc: Arc<Pool>,
    /// "the preprocessing service at ADDRESS", for messages.
    pub preprocess_name: String,
    /// "the magnetic localizer at ADDRESS", for messages.
    pub magloc_name: String,
    /// `authorization` metadata fusion presents downstream (`--downstream-token-file`); `None`:
    /// the client's own is passed on.
    pub credential: Option<AsciiMetadataValue>,
}

/// The `Bearer` metadata value of the token in `path` (its first line, trimmed).
fn credential_from(path: &std::path::Path) -> Result<AsciiMetadataValue, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read the downstream token file {}: {e}", path.display()))?;
    let token = text.lines().next().unwrap_or("").trim();
    if token.is_empty() {
        return Err(format!("the downstream token file {} is empty", path.display()));
    }
    AsciiMetadataValue::try_from(format!("Bearer {token}"))
        .map_err(|_| format!("the downstream token in {} is not printable ASCII", path.display()))
}

/// `request` with the `authorization` metadata `credential`, if any.
fn with_credential<T>(message: T, credential: Option<&AsciiMetadataValue>) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    if let Some(c) = credential {
        request.metadata_mut().insert("authorization", c.clone());
    }
    request
}

/// Reads the TLS files (if any) into the identity; a certificate and a key that do not match
/// are refused here (the rustls configuration is built once on a probe endpoint).
fn identity(config: &Config, settings: ChannelSettings) -> Result<Identity, String> {
    let tls = config.downstream_tls.client_tls().config()?;
    if let Some(t) = &tls {
        balance::channel("https://localhost", None, settings, Some(t))?;
    }
    Ok(Identity { tls })
}

impl Downstream {
    /// The pools of the configured addresses (connected on first use, DNS names resolved once
    /// here and then by [`balance::resolve_every`]); with client TLS files, the identity is
    /// watched for changes every `--reload-interval-ms` until `stop` resolves. Must be called
    /// inside a tokio runtime.
    pub async fn new(
        config: &Config,
        registry: &capsule_service::metrics::Registry,
        stop: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> Result<Self, String> {
        let settings = ChannelSettings {
            connect_timeout: Duration::from_millis(config.connect_timeout_ms.max(1)),
            keepalive: Duration::from_millis(config.keepalive_ms.max(1)),
        };
        let tls = config.downstream_tls.client_tls();
        let files: Vec<std::path::PathBuf> = [&tls.ca, &tls.cert, &tls.key].into_iter().flatten().cloned().collect();
        let identity = if files.is_empty() {
            Reloadable::fixed(identity(config, settings)?)
        } else {
            let for_build = config.clone();
            Reloadable::watch(
                "downstream client TLS identity",
                files,
                config.server.reload_interval(),
                move || identity(&for_build, settings),
                stop,
            )?
        };
        let pool = |service, what, spec: &str| {
            Pool::new(service, what, spec, identity.clone(), settings, registry)
                .map(Arc::new)
                .map_err(|e| format!("{service} address: {e}"))
        };
        let preprocess = pool("preprocess", "the preprocessing service", &config.preprocess_addr)?;
        let magloc = pool("magloc", "the magnetic localizer", &config.magloc_addr)?;
        preprocess.resolve().await;
        magloc.resolve().await;
        Ok(Self {
            preprocess,
            magloc,
            preprocess_name: format!("the preprocessing service at {}", config.preprocess_addr),
            magloc_name: format!("the magnetic localizer at {}", config.magloc_addr),
            credential: config.downstream_token_file.as_deref().map(credential_from).transpose()?,
        })
    }
}

/// A preprocessing answer that is a keyframe makes its frame the reference (the stream's only
/// state); a rejected frame or a skipped one changes nothing.
fn reference(f: &v1::FrameFeatures) -> Anchor {
    if f.is_keyframe && f.error.is_none() { Anchor::Set } else { Anchor::Keep }
}

/// A fit OK becomes the tracker's prior; any other fit clears it (the next sample initialises
/// globally); a sample rejected before fitting changes nothing.
fn prior(m: &v1::MagneticPose) -> Anchor {
    match v1::FitStatus::try_from(m.status) {
        Ok(v1::FitStatus::Ok) => Anchor::Set,
        Ok(v1::FitStatus::Rejected | v1::FitStatus::Unspecified) | Err(_) => Anchor::Keep,
        Ok(_) => Anchor::Clear,
    }
}

/// A Hall sample as a `Track` input (a resumed stream's anchor).
fn sample_input(h: v1::HallSample) -> v1::TrackInput {
    v1::TrackInput { input: Some(v1::track_input::Input::Sample(h)) }
}

/// A checkpoint reply restores the `Track` stream from a start with its state.
fn restore_track(header: &v1::TrackInput, reply: &v1::MagneticPose) -> Option<v1::TrackInput> {
    let state = &reply.checkpoint.as_ref()?.track_state;
    match &header.input {
        Some(v1::track_input::Input::Start(start)) if !state.is_empty() => Some(v1::TrackInput {
            input: Some(v1::track_input::Input::Start(v1::TrackStart { resume_state: state.clone(), ..start.clone() })),
        }),
        _ => None,
    }
}

fn open_error(name: &str, what: &str, status: &Status) -> FusionError {
    match status.code() {
        tonic::Code::InvalidArgument => FusionError::InvalidStart(format!(
            "invalid start: {name} refused the session's {what}: {}",
            status.message()
        )),
        tonic::Code::ResourceExhausted => {
            FusionError::Exhausted(format!("{name} has no room for another session: {}", status.message()))
        }
        tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled | tonic::Code::DeadlineExceeded => {
            FusionError::Unavailable(format!("{name} cannot be reached: {}", status.message()))
        }
        _ => FusionError::downstream(name, "refused the session", status),
    }
}

impl Inner {
    /// Reads and validates the `start`, then opens the downstream streams and the recording.
    pub(super) async fn open(
        &self,
        inbound: &mut Streaming<v1::SessionInput>,
        client_credential: Option<AsciiMetadataValue>,
        identity: Option<&str>,
    ) -> Result<Opened, FusionError> {
        let timeout = self.config.start_timeout();
        let first = stream::read_start(inbound, timeout, "Localize").await?;
        let start = match first.input {
            Some(v1::session_input::Input::Start(s)) => s,
            Some(v1::session_input::Input::Frame(f)) => {
                return Err(FusionError::out_of_order(format!(
                    "frame {} came before `start`: the first message of a Localize stream must be `start`",
                    f.sequence
                )));
            }
            Some(v1::session_input::Input::HallSample(s)) => {
                return Err(FusionError::out_of_order(format!(
                    "hall sample {} came before `start`: the first message of a Localize stream must be `start`",
                    s.sequence
                )));
            }
            Some(v1::session_input::Input::End(_)) => {
                return Err(FusionError::out_of_order(
                    "`end` came before `start`: the first message of a Localize stream must be `start`".into(),
                ));
            }
            None => {
                return Err(FusionError::invalid_message(
                    "the first message is empty: the first message of a Localize stream must be `start`".into(),
                ));
            }
        };
        // A resume: the session's own start, model and anchors come from its snapshot.
        let (start, resumed) = if start.resume_token.is_empty() {
            (start, None)
        } else {
            let (snapshot, lease, token) = self.resume_lookup(&start.resume_token, identity)?;
            let original = snapshot.start.clone().unwrap_or_default();
            (original, Some((snapshot, lease, token)))
        };
        let setup =
            convert::setup_from_start(&start).map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?;
        // One snapshot for the whole start: the session keeps what it gets from it.
        let models = self.models.current();
        let model = match &resumed {
            Some((snapshot, _, _)) => models.get(&snapshot.model_version).map_err(|why| {
                self.metrics.resume_refused("model_missing");
                FusionError::Resume(
                    tonic::Code::FailedPrecondition,
                    format!(
                        "the session runs model {} and this replica does not serve it ({why}); resume on a replica \
                         that serves it (Fusion.GetInfo lists a replica's models)",
                        snapshot.model_version
                    ),
                )
            })?,
            None => if setup.model_version.is_empty() {
                models.default_for(setup.camera_from_magnet.is_some())
            } else {
                models.get(&setup.model_version)
            }
            .map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?,
        };
        let pre_config = match &model {
            Estimator::Network(m) => preprocess_config_for(m),
            Estimator::OdometryEkf { model: m, .. } => {
                if setup.camera_from_magnet.is_none() {
                    return Err(FusionError::InvalidStart(format!(
                        "invalid start: model {} weighs magnetic fits with the network's poses: the start needs a \
                         sensor_layout, a magnet and camera.camera_from_magnet",
                        model.version()
                    )));
                }
                preprocess_config_for(m)
            }
            // The filter only needs the keyframes' times: those of the newest network's
            // preprocessing (the same keyframes as a network session), else the preprocessing
            // service's defaults.
            Estimator::MagneticKalman => {
                if setup.camera_from_magnet.is_none() {
                    return Err(FusionError::InvalidStart(format!(
                        "invalid start: model {} filters magnetic fits: the start needs a sensor_layout, a magnet \
                         and camera.camera_from_magnet",
                        model.version()
                    )));
                }
                models.newest_network().map(preprocess_config_for).unwrap_or_default()
            }
            // The same keyframes, and the classical VO on the frames of the session's camera.
            Estimator::ClassicalVo => {
                if setup.camera_from_magnet.is_none() {
                    return Err(FusionError::InvalidStart(format!(
                        "invalid start: model {} weighs magnetic fits with the classical VO's steps: the start needs \
                         a sensor_layout, a magnet and camera.camera_from_magnet",
                        model.version()
                    )));
                }
                let mut config = models.newest_network().map(preprocess_config_for).unwrap_or_default();
                config.classical_vo = true;
                config.camera = Some(setup.camera.clone());
                config
            }
        };
        let d = &self.downstream;
        let credential = d.credential.clone().or(client_credential);
        let max = self.config.server.max_message_bytes;
        let pre_opener: Opener<v1::PreprocessInput, v1::FrameFeatures> = {
            let credential = credential.clone();
            Arc::new(move |channel, requests| {
                let mut client =
                    PreprocessClient::new(channel).max_decoding_message_size(max).max_encoding_message_size(max);
                let request = with_credential(requests, credential.as_ref());
                Box::pin(async move { client.process(request).await.map(tonic::Response::into_inner) })
            })
        };
        let mag_opener: Opener<v1::TrackInput, v1::MagneticPose> = {
            let credential = credential.clone();
            Arc::new(move |channel, requests| {
                let mut client =
                    MagneticLocalizerClient::new(channel).max_decoding_message_size(max).max_encoding_message_size(max);
                let request = with_credential(requests, credential.as_ref());
                Box::pin(async move { client.track(request).await.map(tonic::Response::into_inner) })
            })
        };
        // Connecting is bounded by the channels' connect timeout; the calls themselves by the
        // downstream's own start handling.
        let limit = Duration::from_millis(self.config.connect_timeout_ms.max(1)) + timeout;
        // A resumed session's downstream streams start from its snapshot: the reference
        // keyframe's frame; the magnetic localizer's checkpoint (exact, its self-calibration
        // with it), or, in a snapshot without one (an older version's), the last well-fitted
        // sample replayed (the tracker's prior only).
        let (frame_anchor, sample_restart) = match &resumed {
            Some((snap, _, _)) => (
                match snap.frame_anchor.clone() {
                    Some(f) => {
                        Restart::Anchor(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(f)) })
                    }
                    None => Restart::Fresh,
                },
                // Only with checkpoints on: a localizer too old to know `resume_state` would
                // ignore it and start fresh without a word (see `--magloc-checkpoints`). If the
                // localizer refuses the state, the link starts from the anchor instead.
                match (&setup.track_start, snap.sample_anchor.clone()) {
                    (Some(track), anchor) if self.config.magloc_checkpoints && !snap.magnetic_state.is_empty() => {
                        Restart::From(
                            v1::TrackInput {
                                input: Some(v1::track_input::Input::Start(v1::TrackStart {
                                    resume_state: snap.magnetic_state.clone(),
                                    ..track.clone()
                                })),
                            },
                            anchor.map(sample_input),
                        )
                    }
                    (_, Some(h)) => Restart::Anchor(sample_input(h)),
                    (_, None) => Restart::Fresh,
                },
            ),
            None => (Restart::Fresh, Restart::Fresh),
        };
        let (pre_tx, pre_inbox) = mpsc::channel(self.config.frame_queue);
        let pre_header = v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(pre_config)) };
        let open_pre = Link::open(
            d.preprocess.clone(),
            pre_opener,
            pre_header,
            self.config.frame_queue,
            pre_inbox,
            reference,
            limit,
            frame_anchor,
        );
        let (mag_tx, open_mag) = match &setup.track_start {
            Some(track) => {
                let (tx, inbox) = mpsc::channel(self.config.sample_queue);
                let header = v1::TrackInput { input: Some(v1::track_input::Input::Start(track.clone())) };
                let open = Link::open(
                    d.magloc.clone(),
                    mag_opener,
                    header,
                    self.config.sample_queue,
                    inbox,
                    prior,
                    limit,
                    sample_restart,
                );
                (Some(tx), Some(open))
            }
            None => (None, None),
        };
        let open_mag = async move {
            match open_mag {
                Some(open) => Some(open.await),
                None => None,
            }
        };
        let (pre, mag) = tokio::join!(open_pre, open_mag);
        let pre_link = pre.map_err(|(s, url)| {
            open_error(&format!("the preprocessing service at {url}"), "preprocessing config", &s)
        })?;
        let mut magnetic_state_refused = None;
        let mag = match (mag, mag_tx) {
            (Some(r), Some(tx)) => Some((
                tx,
                r.map(|mut link| {
                    // A resume whose checkpoint the localizer refused went on from the anchor
                    // sample (as an older snapshot's): said in-band.
                    magnetic_state_refused = link.take_refused();
                    link.with_checkpoints(restore_track, |i| i.encoded_len())
                })
                .map_err(|(s, url)| {
                    open_error(
                        &format!("the magnetic localizer at {url}"),
                        "sensor layout, coils, magnet or resume state",
                        &s,
                    )
                })?,
            )),
            _ => None,
        };
        let recording = if setup.record {
            let header = recorder::header(&start, model.version());
            let flush = Duration::from_millis(self.config.record_flush_ms);
            let recorder = Recorder::start(
                self.config.data_dir.clone(),
                setup.session_id.clone(),
                header,
                self.config.record_queue,
                flush,
            )
            .await
            .map_err(|m| FusionError::Precondition(format!("cannot record the session: {m}")))?;
            tracing::info!(path = %recorder.path().display(), "recording");
            Some(Recording { recorder: Arc::new(recorder), failed: Arc::new(AtomicBool::new(false)) })
        } else {
            None
        };
        let setup = Arc::new(setup);
        let resume = match resumed {
            Some((snapshot, lease, token)) => {
                let core = snapshot.core.as_ref().ok_or_else(|| {
                    FusionError::Resume(tonic::Code::DataLoss, "the session's snapshot has no state".into())
                })?;
                let (core, approximate) = SessionCore::restore(
                    model.clone(),
                    setup.clone(),
                    Duration::from_millis(self.config.magnetic_timeout_ms),
                    self.config.max_pending_magnetic,
                    core,
                    snapshot.keyframe_ns,
                )
                .map_err(|why| {
                    self.metrics.resume_refused("corrupt");
                    FusionError::Resume(
                        tonic::Code::DataLoss,
                        format!("the session's snapshot cannot be restored ({why}): start a new session"),
                    )
                })?;
                let identity = snapshot.identity.clone();
                Some(SessionResume {
                    token,
                    lease,
                    start,
                    identity,
                    from: Some((snapshot, core, approximate)),
                    magnetic_state_refused,
                })
            }
            None => match &self.resume {
                Some(store) => match Token::random().map_err(resume::ResumeError::Io).and_then(|t| {
                    let lease = store.lease(&t)?;
                    Ok((t, lease))
                }) {
                    Ok((token, lease)) => Some(SessionResume {
                        token,
                        lease,
                        start,
                        identity: identity.map(str::to_string),
                        from: None,
                        magnetic_state_refused: None,
                    }),
                    Err(e) => {
                        // The session runs, it just cannot be resumed.
                        tracing::warn!(error = %e, "no resume token for this session");
                        None
                    }
                },
                None => None,
            },
        };
        Ok(Opened { setup, model, pre_tx, pre: pre_link, mag, recording, log: None, live: None, resume })
    }

    /// The snapshot, lock and token of the session `text` resumes, checked against the caller's
    /// `identity`.
    fn resume_lookup(&self, text: &str, identity: Option<&str>) -> Result<(Snapshot, Lease, Token), FusionError> {
        let refuse = |reason: &'static str, code: tonic::Code, message: String| {
            self.metrics.resume_refused(reason);
            tracing::info!(reason, "resume refused");
            FusionError::Resume(code, message)
        };
        let Some(store) = &self.resume else {
            return Err(refuse(
                "disabled",
                tonic::Code::FailedPrecondition,
                "this fusion replica keeps no session snapshots (started without --resume-dir): resume on a replica \
                 sharing the resume directory, or start a new session"
                    .into(),
            ));
        };
        let Some(token) = Token::parse(text) else {
            return Err(refuse(
                "malformed_token",
                tonic::Code::InvalidArgument,
                format!(
                    "invalid start: resume_token is not a resume token (32 hex digits, as the {} response metadata \
                     gave it)",
                    resume::TOKEN_METADATA
                ),
            ));
        };
        let failed = |e: resume::ResumeError| refuse(e.label(), e.code(), e.to_string());
        if !store.snapshot_path(&token).exists() {
            return Err(failed(resume::ResumeError::NotFound));
        }
        let lease = store.lease(&token).map_err(failed)?;
        let snapshot = store.read(&lease).map_err(failed)?;
        if snapshot.identity.as_deref() != identity {
            return Err(refuse(
                "permission_denied",
                tonic::Code::PermissionDenied,
                "this resume token belongs to a session of another identity: only the identity that started a \
                 session may resume it"
                    .into(),
            ));
        }
        Ok((snapshot, lease, token))
    }
}
