//! The one error type of the crate.

/// Why a cluster could not start, a session could not be built or read, or a stream failed.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error(transparent)]
    Sim(#[from] capsule_sim::SimError),
    #[error(transparent)]
    Record(#[from] capsule_record::RecordError),
    #[error("the {service} service did not start: {source}")]
    Start { service: &'static str, source: capsule_service::ServiceError },
    #[error("the {service} service failed: {source}")]
    Failed { service: &'static str, source: capsule_service::ServiceError },
    #[error("cannot connect to {url}: {detail}")]
    Connect { url: String, detail: String },
    #[error("{service} at {url} is not serving: {detail}")]
    NotServing { service: String, url: String, detail: String },
    #[error("{0}")]
    Session(String),
    #[error("{what}: {code:?}: {message}")]
    Rpc { what: String, code: tonic::Code, message: String },
    #[error("{0}")]
    Config(String),
}

impl ClusterError {
    pub(crate) fn rpc(what: impl Into<String>, status: &tonic::Status) -> Self {
        ClusterError::Rpc { what: what.into(), code: status.code(), message: status.message().to_string() }
    }
}
