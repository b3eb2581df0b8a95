#!/usr/bin/env bash
# Runs examples/stream_client.py (a client built only on the `websockets` package from PyPI)
# against `posecast serve` on 127.0.0.1 (CPU backend, the two shipped models: 22-joint and
# H36M-17):
#   tests/interop/stream_client.sh
# It streams 60 frames of ../shared/fixtures/pose-estimators/mhformer_sample_video_3d.json at
# 25 fps (in lockstep: a frame that completes a history waits for its forecast, so the count
# does not depend on the machine's speed), once as they are (H36M-17, world frame: the H36M-17
# model) and once completed to 32 joints (`--layout h36m-32`: the 22-joint model), and checks
# each output: one forecast for each frame once the history holds 10 (51), no errors, the
# model that answered, and the last forecast equal to POST /predict's answer for the same frames.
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

serve_posecast target/stream-serve.log --weights weights/tim-h36m17-10-25.safetensors
addr=$ADDR

# LAYOUT MODEL: stream, then check the output.
stream_and_check() {
  local layout=$1 model=$2
  local out="target/stream-client-$layout.out" last="target/stream-client-$layout-last.json"
  "$venv/bin/python" examples/stream_client.py --url "ws://$addr/v1/stream" --fixture "$fixture" \
    --frames "$frames" --layout "$layout" --lockstep --last-out "$last" | tee "$out"
  # The output: forecasts for frames 10..60, no errors, and the last one POST /predict's.
  local expected=$((frames - 9))
  grep -q "^summary: sent $frames frames, got $expected forecasts, 0 errors$" "$out" \
    || { say "FAILED ($layout): expected $expected forecasts and no errors"; exit 1; }
  [ "$(grep -c '^forecast t_ms=' "$out")" = "$expected" ] || { say "FAILED ($layout): forecast lines"; exit 1; }
  "$venv/bin/python" - "$last" "http://$addr/predict" "$model" <<'PY'
import json, sys, urllib.request
saved = json.load(open(sys.argv[1]))
req = urllib.request.Request(sys.argv[2], data=json.dumps(saved["request"]).encode(), headers={"content-type": "application/json"})
want = json.load(urllib.request.urlopen(req, timeout=30))
got = saved["forecast"]
assert got.keys() == want.keys(), (got.keys(), want.keys())
assert got["model"] == want["model"] == sys.argv[3], (got["model"], want["model"], sys.argv[3])
worst = max(abs(a - b) for fa, fb in zip(got["frames"], want["frames"]) for a, b in zip(fa, fb))
assert len(got["frames"]) == len(want["frames"]) and worst < 1e-5, worst
print(f"{got['layout']}: the last streamed forecast (model {got['model']}) equals POST /predict's (largest difference {worst:.2g} m)")
PY
}
stream_and_check h36m-17 tim-h36m17-10-25
stream_and_check h36m-32 tim-h36m-10-25
say "passed in $((SECONDS - started)) s"
