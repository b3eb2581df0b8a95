# docker compose -f docker/compose.yaml up --build
services:
  posecast:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: posecast:latest
    ports:
      - "8080:8080"
    environment:
      POSECAST_ADDR: "0.0.0.0:8080"
      POSECAST_BACKEND: auto
      # Unset: the shipped 22-joint and H36M-17 models (the image's /app/weights). One file
      # or directory here serves only that.
      # POSECAST_WEIGHTS: /app/weights/tim-h36m-10-25.safetensors
      POSECAST_MAX_BATCH: "256"
      POSECAST_MAX_DELAY_MS: "2"
      POSECAST_QUEUE: "1024"
      POSECAST_LOG_FORMAT: json
      POSECAST_SHUTDOWN_TIMEOUT_S: "25"
      # Set to require `Authorization: Bearer KEY` (or `x-api-key`) on all but the health checks.
      # POSECAST_API_KEY: change-me
    # SIGTERM drains in-flight requests for at most POSECAST_SHUTDOWN_TIMEOUT_S (below this
    # grace period, so the server exits on its own terms before the SIGKILL).
    stop_grace_period: 30s
    # The server writes nothing; Mesa's shader cache goes to a tmpfs.
    read_only: true
    tmpfs:
      - /app/.cache
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
