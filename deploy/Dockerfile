# syntax=docker/dockerfile:1
#
# One image for the four services of the capsule cluster: the all-in-one `capsule` binary
# (`capsule serve preprocess|magloc|fusion|trainer|all`) and the default model bundles.
# Build from the repository root:
#
#   docker build -f deploy/Dockerfile -t capsule:dev .
#
# Not tested here (no docker on the build machine): see deploy/README.md.

# ---- build ----------------------------------------------------------------------------------
# The toolchain is pinned by rust-toolchain.toml (1.95.0); this tag carries that toolchain, so
# rustup downloads nothing. The C compiler of the full image builds mcap's vendored zstd/lz4.
FROM rust:1.95.0-bookworm AS build
WORKDIR /src
COPY . .
# Protobuf contracts compile in pure Rust (protox): no protoc. The cache mounts keep the crate
# registry and the target directory between builds.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p capsule-cli \
    && install -D -m 0755 target/release/capsule /out/capsule

# ---- runtime --------------------------------------------------------------------------------
FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin capsule \
    && mkdir -p /data \
    && chown 10001:10001 /data
COPY --from=build /out/capsule /usr/local/bin/capsule
# The committed default bundles (fusion + DVO); fusion serves them, the trainer lists them.
COPY models/ /models/
USER 10001:10001
# Every option of every service is also an environment variable (`capsule serve <service>
# --help`); the manifests in deploy/k8s set them. Listen on all interfaces inside the pod.
ENV CAPSULE_GRPC_ADDR=0.0.0.0:50051 \
    CAPSULE_METRICS_ADDR=0.0.0.0:9090 \
    FUSION_MODELS_DIR=/models \
    FUSION_DATA_DIR=/data/recordings \
    TRAINER_REGISTRY=/data/models \
    TRAINER_DATA_ROOT=/data \
    CAPSULE_MODELS_DIR=/models \
    CAPSULE_DATA_DIR=/data/recordings \
    CAPSULE_TRAINER_REGISTRY=/data/models \
    RUST_LOG=info
EXPOSE 50051 9090
# `capsule serve` stops gracefully on SIGTERM (what Kubernetes sends) as on Ctrl-C.
ENTRYPOINT ["/usr/local/bin/capsule", "serve"]
CMD ["fusion"]
