#!/usr/bin/env bash
# Runs tests/interop/triton_client.py (Triton's own HTTP client against the Open Inference
# Protocol endpoints) against `posecast serve` on 127.0.0.1 (what .ci/run runs):
#   tests/interop/triton_client.sh
# Installs `tritonclient[http]` from PyPI into .venv-triton/ (gitignored) when missing, builds
# the server (release, no trainer) and serves the shipped weights on the CPU (the venv through
# tests/lib.sh's python_venv_with). Prints SKIPPED and
# exits 0 only when PyPI cannot be reached to install the client.
set -euo pipefail
cd "$(dirname "$0")/../.."
LIB_TAG="[triton_client.sh]"
source tests/lib.sh
VENV="${POSECAST_TRITON_VENV:-.venv-triton}"
PORT="${POSECAST_TRITON_PORT:-18450}"
SHARED="${POSECAST_SHARED:-../shared}"
started_at=$(date +%s)
say() { lib_say "$*"; }
[ -d "$SHARED/testvectors" ] || { say "FAILED: $SHARED/testvectors not found (set POSECAST_SHARED)"; exit 1; }

if ! "$VENV/bin/python" -c 'import tritonclient.http, numpy' >/dev/null 2>&1; then
  mkdir -p target
  if ! python_venv_with "$VENV" target/triton-pip.log 'tritonclient[http]' numpy; then
    echo "SKIPPED: tests/interop/triton_client.sh: PyPI cannot be reached to install tritonclient[http] ($(tail -n1 target/triton-pip.log))"
    exit 0
  fi
fi

say "building the server: cargo build --release --no-default-features --features cli --bin posecast"
nice cargo build --release --no-default-features --features cli --bin posecast >&2
BINARY="${CARGO_TARGET_DIR:-target}/release/posecast"
"$BINARY" serve --addr "127.0.0.1:$PORT" --backend cpu --weights weights/tim-h36m-10-25.safetensors >/tmp/posecast-triton-$$.log 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null; wait "$SERVER" 2>/dev/null; rm -f /tmp/posecast-triton-$$.log' EXIT
for i in $(seq 1 120); do
  "$BINARY" healthcheck --url "http://127.0.0.1:$PORT/readyz" --timeout-s 1 >/dev/null 2>&1 && break
  kill -0 "$SERVER" 2>/dev/null || { cat /tmp/posecast-triton-$$.log >&2; say "FAILED: the server exited"; exit 1; }
  [ "$i" = 120 ] && { say "FAILED: not ready after 60 s"; exit 1; }
  sleep 0.5
done
"$VENV/bin/python" tests/interop/triton_client.py --url "127.0.0.1:$PORT" --testvectors "$SHARED/testvectors"
say "passed in $(( $(date +%s) - started_at )) s"
