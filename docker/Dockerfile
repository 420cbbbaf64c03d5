# syntax=docker/dockerfile:1
# The uspc server. Build from the repository root:
#   docker build -f docker/Dockerfile -t uspc-server .
# Untested on the development machines (no Docker engine there): linted only.

FROM rust:1.95-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY crates ./crates
COPY src ./src
COPY proto ./proto
COPY migrations ./migrations
COPY tests ./tests
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin uspc \
    && cp target/release/uspc /usr/local/bin/uspc

# grpc_health_probe for the HEALTHCHECK (grpc.health.v1.Health, which needs no token).
FROM golang:1.24-bookworm AS probe
ARG GRPC_HEALTH_PROBE_VERSION=v0.4.39
RUN CGO_ENABLED=0 go install github.com/grpc-ecosystem/grpc-health-probe@${GRPC_HEALTH_PROBE_VERSION}

FROM debian:bookworm-slim
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 uspc \
    && useradd --system --uid 10001 --gid uspc --home-dir /data --shell /usr/sbin/nologin uspc \
    && mkdir -p /data/replay \
    && chown -R uspc:uspc /data
COPY --from=builder /usr/local/bin/uspc /usr/local/bin/uspc
COPY --from=probe /go/bin/grpc-health-probe /usr/local/bin/grpc_health_probe
# Every flag of `uspc serve` has an environment variable; USPC_TOKEN (unset here) turns on auth,
# USPC_TLS_CERT and USPC_TLS_KEY (paths of mounted PEM files) turn on TLS on both ports.
ENV USPC_GRPC=0.0.0.0:50051 \
    USPC_HTTP=0.0.0.0:8080 \
    USPC_DB=/data/uspc.db \
    USPC_DATA_DIR=/data/replay
VOLUME ["/data"]
WORKDIR /data
USER 10001:10001
EXPOSE 50051 8080
# With TLS the probe speaks TLS without checking the name: it dials 127.0.0.1, which the
# certificate (issued for the public name) need not list; it checks liveness, not identity.
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s --retries=3 \
    CMD ["/bin/sh", "-c", "grpc_health_probe -addr=127.0.0.1:${USPC_GRPC##*:} ${USPC_TLS_CERT:+-tls -tls-no-verify} || exit 1"]
ENTRYPOINT ["uspc"]
CMD ["serve"]
