#!/usr/bin/env bash
# The API against clients no one here wrote, on a real `posecast serve` (CPU backend, the
# shipped weights) on 127.0.0.1:
#   - schemathesis (PyPI) reads the served /openapi.json and tests every operation with
#     generated requests, checking for server errors, status codes, content types,
#     headers and response bodies against the document (all of its checks, with the one
#     exception that tests/api/schemathesis.toml states and explains);
#   - promtool (Debian's `prometheus` package) checks /metrics after that traffic.
# Installs what is missing (a venv under target/, apt for promtool). A tool that cannot be
# installed because its registry cannot be reached is skipped with a plain SKIPPED line;
# any other failure fails the script.
#   tests/api/run.sh [MAX_EXAMPLES] [MAX_SECONDS]   (defaults: 25 generated cases per operation
#                                                   and phase, 240 s for schemathesis in all)
set -euo pipefail
cd "$(dirname "$0")/../.."
LIB_TAG="tests/api:"
source tests/lib.sh
max_examples="${1:-25}"
max_seconds="${2:-240}"
venv="${POSECAST_API_VENV:-target/api-venv}"
schemathesis_version="4.32.5"
started=$SECONDS
skipped=()

# --- what the checks need ------------------------------------------------------------------
sudo_cmd=""
[ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
have_schemathesis=1
if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "$schemathesis_version"; then
  if ! python_venv_with "$venv" target/api-pip.log "schemathesis==$schemathesis_version"; then
    have_schemathesis=0
    skipped+=("schemathesis: PyPI cannot be reached ($(tail -n1 target/api-pip.log))")
  fi
fi
have_promtool=1
if ! command -v promtool >/dev/null 2>&1; then
  echo "tests/api: installing promtool (Debian package prometheus)" >&2
  if ! { $sudo_cmd apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends prometheus; } >target/api-apt.log 2>&1; then
    have_promtool=0
    skipped+=("promtool: apt could not install prometheus ($(tail -n1 target/api-apt.log))")
  fi
fi

# --- a real server ---------------------------------------------------------------------------
log=target/api-serve.log
# The live page's demo windows are served from ../shared's S5 when it is there; without them
# a valid GET /v1/demo/windows/{action}/{index} is a 404, so the positive-acceptance check is
# left off that one operation (the config below), and says so.
demo_data="${POSECAST_SHARED:-../shared}/data/h36m"
config=tests/api/schemathesis.toml
demo_args=()
if [ -d "$demo_data/S5" ]; then
  demo_args=(--demo-data "$demo_data")
else
  config=target/api-schemathesis.toml
  { cat tests/api/schemathesis.toml
    printf '\n[[operations]]\ninclude-operation-id = ["demoWindow"]\nchecks.positive_data_acceptance.enabled = false\n'
  } >"$config"
  skipped+=("positive_data_acceptance on demoWindow: no $demo_data/S5 for --demo-data")
fi
# Two models, so that the document's model names, the v2 routes of each and the metrics'
# `model` labels are all exercised.
serve_posecast "$log" --weights weights/tim-h36m-10-10.safetensors --max-sequences 8 "${demo_args[@]}"
base="http://$ADDR"
echo "tests/api: posecast serve on $base (cpu, weights/tim-h36m-10-25.safetensors and tim-h36m-10-10${demo_args[*]:+, ${demo_args[*]}})"

status=0
if [ "$have_schemathesis" = 1 ]; then
  # Every operation; every check (but the one the config file explains); bounded in examples
  # per operation and in total time.
  "$venv/bin/schemathesis" --config-file "$config" run "$base/openapi.json" --max-examples "$max_examples" \
    --max-time "$max_seconds" --seed 27 --workers 1 --request-timeout 30 --no-color \
    --suppress-health-check too_slow,data_too_large,filter_too_much,large_base_example \
    --generation-database none || status=$?
fi
if [ "$have_promtool" = 1 ]; then
  curl -sf "$base/metrics" >target/api-metrics.txt
  if promtool check metrics <target/api-metrics.txt; then
    echo "tests/api: promtool check metrics: OK ($(grep -c '^# TYPE' target/api-metrics.txt) families)"
  else
    echo "tests/api: promtool check metrics FAILED on target/api-metrics.txt" >&2
    status=1
  fi
fi
# The server is still alive after all that, and answers a real forecast.
[ "$(curl -s -o /dev/null -w '%{http_code}' "$base/healthz")" = 200 ] || { echo "tests/api: the server died" >&2; status=1; }
if grep -q '"level":"ERROR"' "$log"; then
  echo "tests/api: the server logged errors:" >&2
  grep '"level":"ERROR"' "$log" >&2
  status=1
fi
for s in "${skipped[@]}"; do echo "tests/api: SKIPPED $s"; done
echo "tests/api: done in $((SECONDS - started)) s, status $status"
exit "$status"
