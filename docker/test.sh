#!/usr/bin/env bash
# The server image, built and run for real (what .ci/run runs after the test suite):
#   docker/test.sh
# 1. A base image from Debian's packages (debootstrap; reused by name), the release binary
#    built on the host, the Dockerfile's runtime stage around it (target runtime-prebuilt).
# 2. Against a container (--network host, 127.0.0.1 only, --read-only): /readyz turns 200; a
#    real request (Human3.6M S1 walking from ../shared) answers what `posecast predict` answers
#    on the host, to 0.01 mm; Docker's HEALTHCHECK reaches `healthy`; the process is not root
#    and cannot write its root filesystem; `docker stop` during a burst exits 0 with every
#    accepted request answered.
# 3. The image size, with and without Mesa's drivers.
# Installs what is missing (docker.io, debootstrap, curl, python3). Prints SKIPPED and exits 0
# only when no Docker engine can be started (POSECAST_REQUIRE_DOCKER=1 makes that a failure).
set -euo pipefail
source "$(dirname "$0")/lib.sh"

PORT="${POSECAST_TEST_PORT:-18431}"
SHARED="${POSECAST_SHARED:-$REPO/../shared}"
CONTAINER="posecast-test-$$"
started_at=$(date +%s)
cleanup() {
  docker rm -f "$CONTAINER" >/dev/null 2>&1 || true
  cleanup_lib
}
trap cleanup EXIT
fail() { say "FAILED: $*"; docker logs --tail 30 "$CONTAINER" >&2 2>&1 || true; exit 1; }

need curl:curl python3:python3
if ! ensure_docker; then
  [ "${POSECAST_REQUIRE_DOCKER:-0}" = 1 ] && { say "FAILED: no Docker engine could be started"; exit 1; }
  echo "SKIPPED: docker/test.sh: no Docker engine could be started here (see the dockerd log above)"
  exit 0
fi
[ -f "$SHARED/testvectors/fk_S1_walking_1.safetensors" ] \
  || { say "FAILED: $SHARED/testvectors not found: the real request is built from it (set POSECAST_SHARED)"; exit 1; }
ensure_base_image
build_binary
build_image

# --- the image -----------------------------------------------------------------------------
size_mb() { docker image inspect -f '{{.Size}}' "$1" | awk '{printf "%.1f", $1/1e6}'; }
size=$(size_mb "$IMAGE")
base=$(size_mb "$BASE_IMAGE")
say "image $IMAGE: $size MB (base $base MB)"
user=$(docker image inspect -f '{{.Config.User}}' "$IMAGE")
[ -n "$user" ] && [ "$user" != root ] && [ "$user" != 0 ] || fail "the image runs as '$user'"

# --- one container, read-only, loopback only ------------------------------------------------
curl -s -o /dev/null --max-time 2 "http://127.0.0.1:$PORT/" && fail "127.0.0.1:$PORT is already in use (set POSECAST_TEST_PORT)"
docker run -d --name "$CONTAINER" --network host --read-only \
  -e POSECAST_ADDR="127.0.0.1:$PORT" -e POSECAST_BACKEND=cpu \
  --health-interval 2s \
  "$IMAGE" >/dev/null
url="http://127.0.0.1:$PORT"
for i in $(seq 1 120); do
  [ "$(curl -s -o /dev/null -w '%{http_code}' "$url/readyz" || true)" = 200 ] && break
  [ "$(docker inspect -f '{{.State.Running}}' "$CONTAINER")" = true ] || fail "the container exited"
  [ "$i" = 120 ] && fail "/readyz not 200 after 60 s"
  sleep 0.5
done
say "ok: /readyz 200 after $i polls"

# The image's own HEALTHCHECK command (it follows POSECAST_ADDR); only its interval is shortened.
for i in $(seq 1 60); do
  h=$(docker inspect -f '{{.State.Health.Status}}' "$CONTAINER")
  [ "$h" = healthy ] && break
  [ "$i" = 60 ] && fail "health $h after 60 s"
  sleep 1
done
say "ok: Docker health: healthy"

uid=$(docker exec "$CONTAINER" id -u)
[ "$uid" != 0 ] || fail "the server runs as root"
docker exec "$CONTAINER" sh -c 'touch /app/x 2>/dev/null || touch /x 2>/dev/null' && fail "the root filesystem is writable"
[ "$(docker inspect -f '{{.HostConfig.ReadonlyRootfs}}' "$CONTAINER")" = true ] || fail "not --read-only"
say "ok: runs as uid $uid ($user), root filesystem read-only"

# --- the same forecast as `posecast predict` on the host ------------------------------------
python3 "$REPO/docker/make_request.py" "$SHARED" predict >"$WORK/request.json"
"$BINARY" predict --weights "$REPO/weights/tim-h36m-10-25.safetensors" --backend cpu --input "$WORK/request.json" >"$WORK/host.json"
code=$(curl -s -o "$WORK/container.json" -w '%{http_code}' -H 'content-type: application/json' --data-binary @"$WORK/request.json" "$url/predict")
[ "$code" = 200 ] || fail "POST /predict: $code $(cat "$WORK/container.json")"
python3 - "$WORK/host.json" "$WORK/container.json" <<'EOF' || fail "the container's forecast differs from the host's"
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
fa, fb = a["frames"], b["frames"]
assert len(fa) == len(fb) == 25 and all(len(x) == len(y) == 96 for x, y in zip(fa, fb)), "shapes"
diff = max(abs(x - y) for ra, rb in zip(fa, fb) for x, y in zip(ra, rb))
moved = max(abs(x - y) for x, y in zip(fa[-1], json.load(open(sys.argv[1].replace("host.json", "request.json")))["frames"][-1]))
print(f"max |container - host| = {diff:.2e} mm over 25 x 96 values (the forecast moves up to {moved:.0f} mm)", file=sys.stderr)
assert diff <= 0.01, diff
EOF
say "ok: POST /predict in the container = posecast predict on the host (to 0.01 mm)"

# A world-frame request: the image carries the learned root forecast the host uses by default.
world="$REPO/examples/requests/world-30fps.json"
(cd "$REPO" && "$BINARY" predict --weights weights/tim-h36m-10-25.safetensors --backend cpu --input "$world") >"$WORK/host-world.json"
code=$(curl -s -o "$WORK/container-world.json" -w '%{http_code}' -H 'content-type: application/json' --data-binary @"$world" "$url/predict")
[ "$code" = 200 ] || fail "POST /predict (world frame): $code $(cat "$WORK/container-world.json")"
python3 - "$WORK/host-world.json" "$WORK/container-world.json" <<'EOF' || fail "the container's world-frame forecast differs from the host's"
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
assert len(a["root"]) == len(b["root"]) > 0, "roots"
diff = max(abs(x - y) for key in ("frames", "root") for ra, rb in zip(a[key], b[key]) for x, y in zip(ra, rb))
print(f"world frame: max |container - host| = {diff:.2e} over the frames and the root", file=sys.stderr)
assert diff <= 1e-5, diff
EOF
# The log read whole first: under pipefail, `grep -q` closing the pipe early would fail it.
container_log=$(docker logs "$CONTAINER" 2>&1)
grep -q "learned root forecast loaded" <<<"$container_log" || fail "the container did not load the learned root forecast"
say "ok: a world-frame request in the container = on the host (the learned root forecast in the image)"

# The image's default models: the shipped 22-joint and H36M-17 ones, so pose-estimator frames
# (the README's MHFormer example, 17 joints, metres, 30 fps) are answered as on the host.
models=$(curl -s "$url/v1/models")
python3 - "$models" <<'EOF' || fail "the container does not serve both shipped models: $models"
import json, sys
names = [m["name"] for m in json.loads(sys.argv[1])["models"]]
assert names == ["tim-h36m-10-25", "tim-h36m17-10-25"], names
EOF
estimator="$REPO/examples/requests/mhformer-h36m17-30fps.json"
(cd "$REPO" && "$BINARY" predict --weights weights/tim-h36m17-10-25.safetensors --backend cpu --input "$estimator") >"$WORK/host-17.json"
code=$(curl -s -o "$WORK/container-17.json" -w '%{http_code}' -H 'content-type: application/json' --data-binary @"$estimator" "$url/predict")
[ "$code" = 200 ] || fail "POST /predict (H36M-17): $code $(cat "$WORK/container-17.json")"
python3 - "$WORK/host-17.json" "$WORK/container-17.json" <<'EOF' || fail "the container's H36M-17 forecast differs from the host's"
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
assert a["model"] == b["model"] == "tim-h36m17-10-25", (a["model"], b["model"])
assert len(a["frames"]) == len(b["frames"]) > 0 and all(len(f) == 51 for f in b["frames"]), "shapes"
keys = [k for k in ("frames", "root") if k in a]
diff = max(abs(x - y) for key in keys for ra, rb in zip(a[key], b[key]) for x, y in zip(ra, rb))
print(f"H36M-17: max |container - host| = {diff:.2e} over {' and '.join(keys)}", file=sys.stderr)
assert diff <= 1e-5, diff
EOF
say "ok: the image serves both shipped models; an H36M-17 request in the container = on the host"

# --- docker stop during a burst: exit 0, every accepted request answered ---------------------
# 8 clients each send up to 400 requests; `docker stop` comes 1 s in. A request the server
# accepted must get 200; one sent after it stopped listening is refused (curl exit 7) and was
# never accepted. Anything else (a reset, an empty reply, a 5xx) is a lost request.
burst() {
  for _ in $(seq 1 400); do
    out=$(curl -s -o /dev/null -w '%{http_code}' --max-time 30 -H 'content-type: application/json' \
      --data-binary @"$WORK/request.json" "$url/predict") && rc=0 || rc=$?
    echo "$rc $out"
    [ "$rc" = 7 ] && break
  done >"$WORK/burst.$1"
}
server_answered() { docker logs "$CONTAINER" 2>&1 | grep '"path":"/predict"' | grep -c '"status":200' || true; }
before=$(server_answered)
burst_pids=()
for c in $(seq 1 8); do
  burst "$c" &
  burst_pids+=("$!")
done
sleep 1
docker stop -t 30 "$CONTAINER" >/dev/null
# Only the clients: a bare `wait` would also wait for the dockerd this script may have started.
wait "${burst_pids[@]}"
exit_code=$(docker inspect -f '{{.State.ExitCode}}' "$CONTAINER")
answered=$(cat "$WORK"/burst.* | grep -c '^0 200$' || true)
refused=$(cat "$WORK"/burst.* | grep -c '^7 ' || true)
lost=$(cat "$WORK"/burst.* | grep -vc -e '^0 200$' -e '^7 ' || true)
say "docker stop during a burst: exit $exit_code; $answered answered, $refused refused after intake stopped, $lost lost"
[ "$exit_code" = 0 ] || fail "docker stop: exit $exit_code"
[ "$lost" = 0 ] || { cat "$WORK"/burst.* | grep -v -e '^0 200$' -e '^7 ' | sort | uniq -c >&2; fail "$lost accepted requests were not answered"; }
[ "$answered" -gt 0 ] || fail "no request was answered before the stop"
# The server's own account (its access log): every request it answered reached its client,
# and none failed there.
served=$(( $(server_answered) - before ))
[ "$served" = "$answered" ] || fail "the server answered $served requests, the clients received $answered"
docker logs "$CONTAINER" 2>&1 | grep '"path":"/predict"' | grep -q '"request failed"' && fail "the server logged a failed /predict"
docker logs "$CONTAINER" 2>&1 | tail -n 3 >&2
say "ok: docker stop drained: exit 0, 0 lost"

# --- what Mesa's drivers add ------------------------------------------------------------------
docker build -q -f "$REPO/docker/Dockerfile" --target runtime-prebuilt \
  --build-arg RUNTIME_IMAGE="$BASE_IMAGE" --build-arg APT_MIRROR="$DEBIAN_MIRROR" --build-arg MESA_DRIVERS=false \
  -t "$IMAGE-nomesa" "$WORK/context" >/dev/null
nomesa=$(size_mb "$IMAGE-nomesa")
docker rmi "$IMAGE-nomesa" >/dev/null
say "image size: $size MB with Mesa's Vulkan drivers, $nomesa MB without (base $base MB)"
awk -v s="$nomesa" 'BEGIN { exit !(s < 150) }' || fail "the image without Mesa is $nomesa MB, over the 150 MB goal"
say "docker/test.sh: all checks passed in $(( $(date +%s) - started_at )) s"
