//! Compiles `proto/capsule/v1/*.proto` in pure Rust (protox: no protoc on any machine), generates
//! the prost messages and tonic clients/servers, and writes the encoded file descriptor set to
//! `OUT_DIR` for gRPC server reflection.

use std::path::PathBuf;

use prost::Message;

const PROTO_FILES: &[&str] = &[
    "capsule/v1/common.proto",
    "capsule/v1/preprocess.proto",
    "capsule/v1/magloc.proto",
    "capsule/v1/fusion.proto",
    "capsule/v1/trainer.proto",
    "capsule/v1/sessions.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest_dir.join("../../proto");
    println!("cargo:rerun-if-changed={}", proto_root.display());
    for file in PROTO_FILES {
        println!("cargo:rerun-if-changed={}", proto_root.join(file).display());
    }

    let fds = protox::compile(PROTO_FILES, [&proto_root])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("capsule_descriptor.bin"), fds.encode_to_vec())?;

    tonic_prost_build::configure().build_client(true).build_server(true).compile_fds(fds)?;
    Ok(())
}
