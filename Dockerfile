#   docker build -t cbc-transfer .
#   export CBC_TRANSFER_API_TOKEN="$(openssl rand -hex 32)"
#   docker run -d -p 8080:8080 -v cbc-transfer-data:/data \
#       -e CBC_TRANSFER_API_TOKEN cbc-transfer
#
# The image listens on 0.0.0.0, and the server refuses a non-loopback address
# without an API token, so a container started without CBC_TRANSFER_API_TOKEN
# exits at once. The token is given at run time, never baked in: anyone who can
# pull an image can read its layers.
#
# tests/deploy_consistency.rs keeps this file, compose.yaml and .dockerignore
# in agreement with the binary's own command line; .ci/docker-suite builds it
# and runs the image.

# Where the runtime stage takes the binary from: the `builder` stage below
# (the default), or an image that already holds it at the same path. CI has
# built the release binary on the same Debian release before it builds the
# image, so it passes `--build-arg BINARY_FROM=<an image with that binary>`
# instead of compiling the crate a second time; BuildKit then skips the
# stages the runtime does not use.
ARG BINARY_FROM=builder

# The builder is Debian 12 (glibc 2.36); the runtime stage below must be the
# same release, or the binary may need a newer glibc than the runtime has.
FROM rust:1.95-slim-bookworm AS chef
RUN cargo install cargo-chef --locked --version 0.1.78
WORKDIR /app

FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

# The recipe changes only with Cargo.toml and Cargo.lock, so the dependency
# layer is rebuilt only when they change, not on every source edit.
FROM chef AS builder
COPY --from=planner /app/recipe.json recipe.json
# Same profile and flags as the build below, or it would compile the
# dependencies again instead of reusing these.
RUN cargo chef cook --release --locked --recipe-path recipe.json
COPY . .
# The build .ci/run does.
RUN cargo build --release --locked

FROM ${BINARY_FROM} AS binary

# Nothing is installed: the binary links only libc, libm and libgcc_s, which
# the base image has; SQLite is compiled in; it makes no outbound TLS
# connections, so it needs no CA certificates.
FROM debian:bookworm-slim AS runtime
# A fixed uid, so that a bind-mounted /data can be chowned to it on the host
# and a Kubernetes runAsNonRoot check can verify it.
RUN groupadd --gid 10001 cbc-transfer \
    && useradd --uid 10001 --gid 10001 --no-create-home --no-log-init \
        --home-dir /nonexistent --shell /usr/sbin/nologin cbc-transfer \
    && mkdir /data \
    && chown 10001:10001 /data
COPY --from=binary /app/target/release/cbc-transfer /usr/local/bin/cbc-transfer
COPY examples /usr/share/cbc-transfer/examples
ENV CBC_TRANSFER_BIND=0.0.0.0:8080 \
    CBC_TRANSFER_DB=/data/cbc-transfer.db
# After the chown: a new named volume is filled from the image's /data,
# ownership included, so the server can create its database there.
VOLUME /data
# Relative paths (a backup, `run`'s output) land in the volume, the one
# place this user can write.
WORKDIR /data
USER 10001:10001
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=10s --start-period=15s --retries=3 \
    CMD ["cbc-transfer", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["cbc-transfer"]
CMD ["serve"]
