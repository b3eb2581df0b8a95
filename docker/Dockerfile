# syntax=docker/dockerfile:1
# posecast server image. Build from the repository root:
#   docker build -f docker/Dockerfile -t posecast .
# or `docker compose -f docker/compose.yaml up --build`.

# ---- build -------------------------------------------------------------------------------
FROM rust:1-bookworm AS builder
WORKDIR /src
# Everything but what .dockerignore leaves out (target/, runs/, .git).
COPY . .
# The `train` feature (candle) is not part of the server.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --no-default-features --bin posecast \
 && cp target/release/posecast /usr/local/bin/posecast

# ---- runtime -----------------------------------------------------------------------------
FROM debian:bookworm-slim
# The Vulkan loader for wgpu; Mesa's Vulkan drivers (llvmpipe, AMD, Intel) as a fallback.
# On NVIDIA hosts the container toolkit mounts the driver's own Vulkan ICD (graphics capability).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 mesa-vulkan-drivers \
 && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin posecast
WORKDIR /app
COPY --from=builder /usr/local/bin/posecast /usr/local/bin/posecast
# The shipped weights (the trainer writes weights/tim-h36m-10-25.safetensors).
COPY --chown=posecast:posecast weights/ /app/weights/
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    POSECAST_ADDR=0.0.0.0:8080 \
    POSECAST_WEIGHTS=/app/weights/tim-h36m-10-25.safetensors \
    POSECAST_BACKEND=auto \
    POSECAST_LOG_FORMAT=json \
    RUST_LOG=info
USER posecast
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["posecast", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
# SIGTERM (docker stop) drains requests in flight, then exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["posecast"]
CMD ["serve"]
