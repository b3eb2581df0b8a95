# Shared by the scripts under tests/ that run clients against a real server (sourced, not
# run; docker/lib.sh is the Docker scripts' counterpart). Each script sets LIB_TAG, the
# prefix of every line these functions print (`tests/api:`, `[stream_client.sh]`), and runs
# from the repository root.
#
#   python_venv_with VENV LOG SPEC...   a venv with pip's SPECs in it
#   websockets_venv VENV LOG            python_venv_with the pinned `websockets`, reused when there
#   serve_posecast LOG [FLAG...]        `posecast serve` on 127.0.0.1:0, ready; sets ADDR
#
# Policy, as in every script here: a tool that cannot be installed because its registry
# cannot be reached is the caller's to skip (with its own SKIPPED line); any other failure
# prints what went wrong and exits 1.

lib_say() { echo "$LIB_TAG $*" >&2; }

lib_as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi
}

# A venv at VENV (Debian's python3-venv from apt first, when python3 cannot make one) with
# pip's SPECs installed, pip's output in LOG. Returns 1 when PyPI cannot be reached (LOG
# says why: its last line makes a good SKIPPED reason); exits 1 on any other failure.
python_venv_with() {
  local venv=$1 log=$2
  shift 2
  if ! python3 -m venv "$venv" >/dev/null 2>&1; then
    lib_say "installing python3-venv"
    # Explicit exits: a caller's `if !` turns off `set -e` in here.
    { lib_as_root apt-get update -qq && DEBIAN_FRONTEND=noninteractive lib_as_root apt-get install -y -qq python3-venv >/dev/null; } || exit 1
    python3 -m venv "$venv" || exit 1
  fi
  lib_say "installing $* into $venv"
  if ! "$venv/bin/pip" install -q --disable-pip-version-check "$@" >"$log" 2>&1; then
    if grep -qiE "connection|resolve|network|timed out|No matching distribution" "$log"; then
      return 1
    fi
    cat "$log" >&2
    exit 1
  fi
}

# The `websockets` of examples/stream_client.py and tests/browser/drive.py, pinned, in VENV:
# kept when VENV already has that version, else python_venv_with (returns 1 when PyPI cannot be
# reached, LOG saying why).
WEBSOCKETS_VERSION="15.0.1"
websockets_venv() {
  local venv=$1 log=$2
  "$venv/bin/python" -c "import websockets, sys; sys.exit(websockets.__version__ != '$WEBSOCKETS_VERSION')" >/dev/null 2>&1 && return 0
  python_venv_with "$venv" "$log" "websockets==$WEBSOCKETS_VERSION"
}

# Build target/debug/posecast, then serve the shipped weights on the CPU on a free loopback
# port with JSON logs into LOG, plus FLAGs (another `--weights` serves a second model). Sets
# SERVER (its PID; every server started is stopped on exit, through an EXIT trap) and ADDR (host:port, read from the log's `listening` line), and returns once
# /readyz answers 200. A server that exits, never listens or is not ready within 60 s
# prints LOG and fails the script.
serve_posecast() {
  local log=$1
  shift
  cargo build -q --bin posecast
  target/debug/posecast serve --backend cpu --weights weights/tim-h36m-10-25.safetensors \
    --addr 127.0.0.1:0 --log-format json "$@" >"$log" 2>&1 &
  SERVER=$!
  # Every server this shell started, so that a second call does not leave the first running.
  SERVERS="${SERVERS:-} $SERVER"
  trap 'for s in $SERVERS; do kill "$s" 2>/dev/null || true; wait "$s" 2>/dev/null || true; done' EXIT
  ADDR=""
  # Up to 120 s: --demo-data reads the S5 recordings before it listens.
  for _ in $(seq 1 1200); do
    ADDR=$(grep -o '"addr":"127.0.0.1:[0-9]*"' "$log" | head -n1 | cut -d'"' -f4 || true)
    [ -n "$ADDR" ] && break
    kill -0 "$SERVER" 2>/dev/null || { cat "$log" >&2; lib_say "FAILED: the server exited"; exit 1; }
    sleep 0.1
  done
  [ -n "$ADDR" ] || { cat "$log" >&2; lib_say "FAILED: no 'listening' line"; exit 1; }
  for i in $(seq 1 600); do
    target/debug/posecast healthcheck --url "http://$ADDR/readyz" --timeout-s 1 >/dev/null 2>&1 && return 0
    [ "$i" = 600 ] && { cat "$log" >&2; lib_say "FAILED: not ready after 60 s"; exit 1; }
    sleep 0.1
  done
}
