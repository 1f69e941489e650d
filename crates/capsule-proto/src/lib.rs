//! The gRPC contracts of the capsule localization cluster, package `capsule.v1`.
//!
//! Generated at build time from `proto/capsule/v1/*.proto`; read those files for the meaning,
//! unit and frame of every field. These are wire types: services convert them into validated
//! domain types at the edge and the algorithms never see them.

/// Package `capsule.v1`: messages, clients (`*_client`) and servers (`*_server`).
pub mod v1 {
    #![allow(missing_docs, missing_debug_implementations, clippy::all, clippy::pedantic)]
    tonic::include_proto!("capsule.v1");
}

/// The encoded `FileDescriptorSet` of every `capsule.v1` file, for server reflection
/// (`tonic_reflection::server::Builder::register_encoded_file_descriptor_set`).
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("capsule_descriptor");

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;

    #[test]
    fn descriptor_set_names_every_service() {
        let fds =
            prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).expect("the embedded descriptor set decodes");
        let services: Vec<String> =
            fds.file.iter().flat_map(|f| f.service.iter().filter_map(|s| s.name.clone())).collect();
        for wanted in ["Preprocess", "MagneticLocalizer", "Fusion", "Trainer"] {
            assert!(services.iter().any(|s| s == wanted), "missing {wanted} in {services:?}");
        }
    }

    #[test]
    fn session_input_round_trips() {
        let input = v1::SessionInput {
            input: Some(v1::session_input::Input::Frame(v1::Frame {
                sequence: 7,
                timestamp_ns: 1_000,
                encoding: v1::FrameEncoding::RawGray8 as i32,
                width: 2,
                height: 1,
                data: vec![1, 2],
            })),
        };
        let decoded = v1::SessionInput::decode(input.encode_to_vec().as_slice()).expect("a message we encoded decodes");
        assert_eq!(decoded, input);
    }
}
