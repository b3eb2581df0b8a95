# posecast server image. Build from the repository root, where a registry is reachable:
#   docker build -f docker/Dockerfile -t posecast .
# or `docker compose -f docker/compose.yaml up --build`. The bases are arguments
# (BUILDER_IMAGE, RUNTIME_IMAGE), e.g. for a mirror or a base made with debootstrap.
#
# Stages: `runtime-base` (the slim runtime: Vulkan loader, Mesa, non-root user, health check,
# command), then two ways to put the binary in it: `runtime-prebuilt` packages a binary built
# outside (a build context holding `posecast` and `weights/`; what docker/test.sh builds and
# tests, with no registry reachable), and `runtime` (the default, last) builds it in `builder`.
# The prebuilt target comes before the builder so that a build of it never needs the builder's
# base image.

ARG BUILDER_IMAGE=rust:1-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

# ---- runtime base ------------------------------------------------------------------------
FROM ${RUNTIME_IMAGE} AS runtime-base
# Empty: the base's own apt sources. docker/test.sh sets it for a debootstrap base.
ARG APT_MIRROR=
# The Vulkan loader for wgpu; Mesa's Vulkan drivers (llvmpipe, AMD, Intel) as a fallback.
# On NVIDIA hosts the container toolkit mounts the driver's own Vulkan ICD (graphics capability).
# MESA_DRIVERS=false leaves Mesa out (about 100 MB smaller; a CPU-only or NVIDIA-only image).
ARG MESA_DRIVERS=true
RUN if [ -n "$APT_MIRROR" ]; then echo "deb $APT_MIRROR bookworm main" > /etc/apt/sources.list; fi \
 && apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 \
 && if [ "$MESA_DRIVERS" = true ]; then apt-get install -y --no-install-recommends mesa-vulkan-drivers; fi \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /var/cache/apt/archives/*.deb
RUN groupadd --system --gid 10001 posecast \
 && useradd --system --uid 10001 --gid 10001 --home-dir /app --shell /usr/sbin/nologin posecast
# The working directory holds weights/ (copied below), so `serve`'s default weights, the
# shipped 22-joint and H36M-17 models, resolve here; POSECAST_WEIGHTS=FILE-or-DIR (one value)
# or `serve --weights ...` repeated serves others.
WORKDIR /app
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    POSECAST_ADDR=0.0.0.0:8080 \
    POSECAST_BACKEND=auto \
    POSECAST_LOG_FORMAT=json \
    RUST_LOG=info
# Numeric, so that Kubernetes' runAsNonRoot can check it without the image's /etc/passwd.
USER 10001:10001
EXPOSE 8080
# `posecast healthcheck` probes http://127.0.0.1:PORT/healthz, PORT from POSECAST_ADDR, so
# the check follows the address the server is given (docker run -e POSECAST_ADDR=...).
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["posecast", "healthcheck"]
# SIGTERM (docker stop) drains requests in flight, then exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["posecast"]
CMD ["serve"]

# ---- runtime around a binary built outside (docker/test.sh) --------------------------------
FROM runtime-base AS runtime-prebuilt
COPY posecast /usr/local/bin/posecast
COPY weights/ /app/weights/

# ---- build -------------------------------------------------------------------------------
FROM ${BUILDER_IMAGE} AS builder
WORKDIR /src
# Everything but what .dockerignore leaves out (target/, runs/, .git).
COPY . .
# The binary without the `train` feature (candle): the `cli` feature is every command but train.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --no-default-features --features cli --bin posecast \
 && cp target/release/posecast /usr/local/bin/posecast

# ---- runtime (default) -------------------------------------------------------------------
FROM runtime-base AS runtime
COPY --from=builder /usr/local/bin/posecast /usr/local/bin/posecast
# The shipped weights: the models `serve` serves by default, and the learned root forecast.
COPY weights/ /app/weights/
