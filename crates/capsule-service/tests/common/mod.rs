//! What the server tests share.
#![allow(dead_code, clippy::unwrap_used)]

use tonic::transport::Channel;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;

/// A reflection `ListServices` call over plaintext with a bearer token: the smallest call that
/// passes the authentication layer (health does not need a token).
pub async fn list_services(addr: std::net::SocketAddr, token: &str) -> Result<(), tonic::Status> {
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut request = tonic::Request::new(tokio_stream::iter([ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    }]));
    request.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    let mut replies = ServerReflectionClient::new(channel).server_reflection_info(request).await?.into_inner();
    replies.message().await.map(|_| ())
}
