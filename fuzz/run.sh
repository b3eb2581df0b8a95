#!/usr/bin/env bash
# Fuzz every target for a bounded time; fail on any crash, panic or timeout.
#   fuzz/run.sh [SECONDS]     (default 60 per target; .ci/run gives 45)
# Targets (fuzz_targets/): parse_request (request bodies), load_weights (safetensors
# files), parse_expmap (Human3.6M data files). Each starts from its committed seeds
# (fuzz/seeds/TARGET) plus what earlier runs here found (fuzz/corpus/TARGET, not committed).
# A crash leaves its input under fuzz/artifacts/TARGET/; make it a regular test with the fix.
# cargo-fuzz comes from crates.io when missing; it needs nightly features, which stable Rust
# allows with RUSTC_BOOTSTRAP=1. Skipped (saying so) only when crates.io cannot be reached.
set -euo pipefail
cd "$(dirname "$0")"
seconds="${1:-60}"
targets=(parse_request load_weights parse_expmap)
started=$SECONDS
if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "fuzz: installing cargo-fuzz from crates.io" >&2
  mkdir -p target
  if ! cargo install cargo-fuzz --locked >target/install.log 2>&1; then
    if grep -qiE "failed to (download|query|fetch|get)|could not resolve|network|timed out|spurious" target/install.log; then
      echo "fuzz: SKIPPED all targets: crates.io cannot be reached to install cargo-fuzz ($(tail -n1 target/install.log))"
      exit 0
    fi
    cat target/install.log >&2
    exit 1
  fi
fi
export RUSTC_BOOTSTRAP=1
# No sanitizer: the code under test is safe Rust (a memory error would be a dependency's),
# and ASan would slow both the build and the runs on two cores. Debug assertions on, so an
# arithmetic overflow is a crash too.
build=(--sanitizer none --debug-assertions)
cargo fuzz build "${build[@]}"
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t"
  echo "fuzz: $t for ${seconds} s"
  # -timeout: one input taking 10 s is a hang; -rss_limit_mb: an input that makes the
  # loader allocate without bound is a crash, not a slow machine.
  cargo fuzz run "${build[@]}" "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 2>target/"$t".log || {
    tail -n 60 target/"$t".log >&2
    echo "fuzz: $t FAILED; the input is under fuzz/artifacts/$t/" >&2
    exit 1
  }
  grep -E "stat::number_of_executed_units|Done [0-9]+ runs" target/"$t".log | tail -n 2 | sed "s/^/fuzz: $t: /"
done
echo "fuzz: ${#targets[@]} targets, ${seconds} s each, no crash; $((SECONDS - started)) s in all"
