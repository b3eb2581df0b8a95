#!/usr/bin/env bash
# Runs examples/stream_client.py (a client built only on the `websockets` package from PyPI)
# against `posecast serve` on 127.0.0.1 (CPU backend, the shipped weights):
#   tests/interop/stream_client.sh
# It streams 60 frames of ../shared/fixtures/pose-estimators/mhformer_sample_video_3d.json at
# 25 fps (in lockstep: a frame that completes a history waits for its forecast, so the count
# does not depend on the machine's speed) and checks the output: one forecast for each frame
# once the history holds 10 (51),
# no errors, and the last forecast equal to POST /predict's answer for the same frames.
# Installs websockets into a venv under target/ when missing; prints SKIPPED and exits 0 only
# when PyPI cannot be reached to install it. Any other failure fails the script.
set -euo pipefail
cd "$(dirname "$0")/../.."
LIB_TAG="[stream_client.sh]"
source tests/lib.sh
venv="${POSECAST_STREAM_VENV:-target/stream-venv}"
shared="${POSECAST_SHARED:-../shared}"
fixture="$shared/fixtures/pose-estimators/mhformer_sample_video_3d.json"
frames=60
started=$SECONDS
say() { echo "[stream_client.sh] $*" >&2; }
[ -f "$fixture" ] || { say "FAILED: $fixture not found (set POSECAST_SHARED)"; exit 1; }
mkdir -p target

if ! websockets_venv "$venv" target/stream-pip.log; then
  echo "SKIPPED: tests/interop/stream_client.sh: PyPI cannot be reached to install websockets ($(tail -n1 target/stream-pip.log))"
  exit 0
fi

serve_posecast target/stream-serve.log
addr=$ADDR

out=target/stream-client.out
last=target/stream-client-last.json
"$venv/bin/python" examples/stream_client.py --url "ws://$addr/v1/stream" --fixture "$fixture" \
  --frames "$frames" --lockstep --last-out "$last" | tee "$out"

# The output: forecasts for frames 10..60, no errors, and the last one POST /predict's.
expected=$((frames - 9))
grep -q "^summary: sent $frames frames, got $expected forecasts, 0 errors$" "$out" \
  || { say "FAILED: expected $expected forecasts and no errors"; exit 1; }
[ "$(grep -c '^forecast t_ms=' "$out")" = "$expected" ] || { say "FAILED: forecast lines"; exit 1; }
"$venv/bin/python" - "$last" "http://$addr/predict" <<'PY'
import json, sys, urllib.request
saved = json.load(open(sys.argv[1]))
req = urllib.request.Request(sys.argv[2], data=json.dumps(saved["request"]).encode(), headers={"content-type": "application/json"})
want = json.load(urllib.request.urlopen(req, timeout=30))
got = saved["forecast"]
assert got.keys() == want.keys(), (got.keys(), want.keys())
worst = max(abs(a - b) for fa, fb in zip(got["frames"], want["frames"]) for a, b in zip(fa, fb))
assert len(got["frames"]) == len(want["frames"]) and worst < 1e-5, worst
print(f"the last streamed forecast equals POST /predict's (largest difference {worst:.2g} m)")
PY
say "passed in $((SECONDS - started)) s"
