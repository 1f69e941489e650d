//! The downstream services (preprocess, magloc): clients on shared channels, and opening a
//! session: its `start` read and checked, its `Process` and `Track` streams and its recording.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_proto::v1::preprocess_client::PreprocessClient;
use capsule_service::reload::Reloadable;
use capsule_service::stream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::AsciiMetadataValue;
use tonic::transport::{Channel, ClientTlsConfig};
use tonic::{Status, Streaming};

use super::{Inner, Opened, Recording, preprocess_config_for};
use crate::config::Config;
use crate::convert;
use crate::error::FusionError;
use crate::filter::Estimator;
use crate::recorder::{self, Recorder};

/// The downstream clients, built together from one client TLS identity (multiplexed, lazily
/// connected channels).
#[derive(Debug, Clone)]
pub struct Clients {
    /// `Preprocess` client.
    pub preprocess: PreprocessClient<Channel>,
    /// `MagneticLocalizer` client.
    pub magloc: MagneticLocalizerClient<Channel>,
    /// The channels under the two clients (for health checks).
    pub preprocess_channel: Channel,
    pub magloc_channel: Channel,
}

/// The downstream services. The clients are rebuilt when fusion's client certificate, key or
/// CA files change (`--reload-interval-ms`, see [`capsule_service::reload`]): a session opened
/// after the change connects with the new identity, sessions already running keep the clients
/// (and connections) they opened with; a change that does not build (a certificate without its
/// key yet, an unreadable file) is logged and the previous identity stays in force.
#[derive(Debug, Clone)]
pub struct Downstream {
    clients: Reloadable<Clients>,
    /// "the preprocessing service at URL", for messages.
    pub preprocess_name: String,
    /// "the magnetic localizer at URL", for messages.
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

fn channel(url: &str, config: &Config, tls: Option<ClientTlsConfig>) -> Result<Channel, String> {
    let keepalive = Duration::from_millis(config.keepalive_ms.max(1));
    let mut endpoint = tonic::transport::Endpoint::from_shared(url.to_string()).map_err(|e| format!("{url}: {e}"))?;
    if let Some(tls) = tls {
        if !url.starts_with("https://") {
            return Err(format!(
                "{url}: TLS towards the downstream services (--downstream-ca/-cert) needs an https:// URL"
            ));
        }
        // Builds the rustls configuration now: a certificate and a key that do not match are
        // refused here, before any connection.
        endpoint = endpoint.tls_config(tls).map_err(|e| format!("{url}: TLS: {}", error_chain(&e)))?;
    }
    Ok(endpoint
        .connect_timeout(Duration::from_millis(config.connect_timeout_ms.max(1)))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(keepalive)
        .keep_alive_timeout(keepalive)
        .keep_alive_while_idle(true)
        .connect_lazy())
}

/// `e` and its sources ("TLS: transport error: the certificate and key do not match").
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

impl Clients {
    /// Reads the TLS files (if any) and builds both clients.
    fn build(config: &Config) -> Result<Self, String> {
        let max = config.server.max_message_bytes;
        let tls = config.downstream_tls.client_tls().config()?;
        let preprocess_channel = channel(&config.preprocess_addr, config, tls.clone())?;
        let magloc_channel = channel(&config.magloc_addr, config, tls)?;
        Ok(Self {
            preprocess: PreprocessClient::new(preprocess_channel.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            magloc: MagneticLocalizerClient::new(magloc_channel.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            preprocess_channel,
            magloc_channel,
        })
    }
}

impl Downstream {
    /// Clients for the configured addresses (connected on first use); with client TLS files,
    /// watched for changes every `--reload-interval-ms` until `stop` resolves. Must be called
    /// inside a tokio runtime.
    pub fn new(config: &Config, stop: impl std::future::Future<Output = ()> + Send + 'static) -> Result<Self, String> {
        let tls = config.downstream_tls.client_tls();
        let files: Vec<std::path::PathBuf> = [&tls.ca, &tls.cert, &tls.key].into_iter().flatten().cloned().collect();
        let clients = if files.is_empty() {
            Reloadable::fixed(Clients::build(config)?)
        } else {
            let for_build = config.clone();
            Reloadable::watch(
                "downstream client TLS identity",
                files,
                config.server.reload_interval(),
                move || Clients::build(&for_build),
                stop,
            )?
        };
        Ok(Self {
            clients,
            preprocess_name: format!("the preprocessing service at {}", config.preprocess_addr),
            magloc_name: format!("the magnetic localizer at {}", config.magloc_addr),
            credential: config.downstream_token_file.as_deref().map(credential_from).transpose()?,
        })
    }

    /// The clients in force now (a session keeps the ones it opened with).
    pub fn clients(&self) -> Arc<Clients> {
        self.clients.get()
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
        let setup =
            convert::setup_from_start(&start).map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?;
        // One snapshot for the whole start: the session keeps what it gets from it.
        let models = self.models.current();
        let model = if setup.model_version.is_empty() {
            models.default_for(setup.camera_from_magnet.is_some())
        } else {
            models.get(&setup.model_version)
        }
        .map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?;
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
        let clients = d.clients();
        let credential = d.credential.clone().or(client_credential);
        let (pre_tx, pre_req) = mpsc::channel(self.config.frame_queue);
        pre_tx
            .try_send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(pre_config)) })
            .map_err(|_| FusionError::internal("the frame queue has no room for the config".into()))?;
        let mut preprocess = clients.preprocess.clone();
        let pre_call = with_credential(ReceiverStream::new(pre_req), credential.as_ref());
        let open_pre = async move { preprocess.process(pre_call).await };
        let mag_channel = match &setup.track_start {
            Some(track) => {
                let (tx, rx) = mpsc::channel(self.config.sample_queue);
                tx.try_send(v1::TrackInput { input: Some(v1::track_input::Input::Start(track.clone())) })
                    .map_err(|_| FusionError::internal("the sample queue has no room for the start".into()))?;
                Some((tx, rx))
            }
            None => None,
        };
        let (mag_tx, mag_req) = match mag_channel {
            Some((tx, rx)) => (Some(tx), Some(rx)),
            None => (None, None),
        };
        let mut magloc = clients.magloc.clone();
        let open_mag = async move {
            match mag_req {
                Some(rx) => Some(magloc.track(with_credential(ReceiverStream::new(rx), credential.as_ref())).await),
                None => None,
            }
        };
        // Connecting is bounded by the channels' connect timeout; the calls themselves by the
        // downstream's own start handling.
        let limit = Duration::from_millis(self.config.connect_timeout_ms.max(1)) + timeout;
        let opened = tokio::time::timeout(limit, async { tokio::join!(open_pre, open_mag) }).await;
        let (pre, mag) = opened.map_err(|_| {
            FusionError::Unavailable(format!(
                "{} or {} did not open the session's streams within {} ms",
                d.preprocess_name,
                d.magloc_name,
                limit.as_millis()
            ))
        })?;
        let pre_rx = pre.map_err(|s| open_error(&d.preprocess_name, "preprocessing config", &s))?.into_inner();
        let mag = match (mag, mag_tx) {
            (Some(r), Some(tx)) => Some((
                tx,
                r.map_err(|s| open_error(&d.magloc_name, "sensor layout, coils or magnet", &s))?.into_inner(),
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
        Ok(Opened { setup: Arc::new(setup), model, pre_tx, pre_rx, mag, recording, log: None, clients })
    }
}
