# One image for the four services of the capsule cluster: the all-in-one `capsule` binary
# (`capsule serve preprocess|magloc|fusion|trainer|all`) and the default model bundles.
# Build from the repository root, with BuildKit (the default builder of docker 23 and newer;
# `DOCKER_BUILDKIT=1 docker build` on docker 18.09-20.10), which builds only the stages the
# target needs:
#
#   # the binary compiled inside the build (needs the rust:1.95.0-bookworm image):
#   docker build -f deploy/Dockerfile -t capsule:dev .
#
#   # a binary built beforehand on a bookworm (glibc 2.36) machine, copied in; any base:
#   install -D -m 0755 target/release/capsule deploy/prebuilt/capsule
#   docker build -f deploy/Dockerfile --build-arg BINARY=prebuilt \
#       --build-arg BASE=capsule-base:bookworm -t capsule:dev .
#
# BASE is the runtime base (default: the public debian:bookworm-slim; deploy/base-image.sh
# makes capsule-base:bookworm from Debian's packages where no registry can be reached).
# deploy/smoke.sh builds the second form and runs it: see deploy/README.md.

ARG BASE=debian:bookworm-slim
# Where the binary comes from: `source` (compiled in the `binary-source` stage) or `prebuilt`
# (copied from PREBUILT, a path inside the build context).
ARG BINARY=source
ARG RUST_IMAGE=rust:1.95.0-bookworm

# ---- the binary, compiled here ---------------------------------------------------------------
# The toolchain is pinned by rust-toolchain.toml (1.95.0); this tag carries that toolchain, so
# rustup downloads nothing. The C compiler of the full image builds mcap's vendored zstd/lz4.
FROM ${RUST_IMAGE} AS binary-source
WORKDIR /src
COPY . .
# Protobuf contracts compile in pure Rust (protox): no protoc. The cache mounts keep the crate
# registry and the target directory between builds.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p capsule-cli \
    && install -D -m 0755 target/release/capsule /out/capsule

# ---- the binary, built beforehand -----------------------------------------------------------
FROM scratch AS binary-prebuilt
ARG PREBUILT=deploy/prebuilt/capsule
COPY ${PREBUILT} /out/capsule

FROM binary-${BINARY} AS binary

# ---- runtime --------------------------------------------------------------------------------
FROM ${BASE}
RUN groupadd --system --gid 10001 capsule \
    && useradd --system --uid 10001 --gid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin capsule \
    && mkdir -p /data \
    && chown 10001:10001 /data
COPY --from=binary /out/capsule /usr/local/bin/capsule
# The committed default bundles (fusion + DVO); fusion serves them, the trainer lists them.
COPY models/ /models/
USER 10001:10001
# Every option of every service is also an environment variable (`capsule serve <service>
# --help`); the manifests in deploy/k8s set them. Listen on all interfaces inside the pod
# (a service refuses plaintext there unless CAPSULE_INSECURE=true or TLS is configured).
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
# `capsule serve` stops gracefully on SIGTERM (what Kubernetes and `docker stop` send) as on
# Ctrl-C.
ENTRYPOINT ["/usr/local/bin/capsule", "serve"]
CMD ["fusion"]
