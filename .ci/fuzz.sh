#!/usr/bin/env bash
# Builds every cargo-fuzz target (fuzz/) and runs each for a bounded time on
# a scratch copy of its committed seed corpus; fails if any target crashes,
# hangs (-timeout), or runs out of memory. See docs/FUZZING.md.
#
#   bash .ci/fuzz.sh                       # CI: 45 s per target, about 5 min in all
#   FUZZ_SECONDS=600 bash .ci/fuzz.sh      # a longer campaign
#   FUZZ_TARGETS="cloud_pcd" bash .ci/fuzz.sh
#
# Environment: FUZZ_SECONDS (per target, default 45), FUZZ_TARGETS (default
# all), FUZZ_SANITIZER (address, or none; default address, falling back to
# none if the address sanitizer cannot be built), FUZZ_LOG_DIR (keep the
# libFuzzer logs there; default a temporary directory).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
secs=${FUZZ_SECONDS:-45}
targets=${FUZZ_TARGETS:-"blob_describe cloud_npy cloud_pnv_bin cloud_kitti_bin cloud_pcd checkpoint_convert"}
sanitizer=${FUZZ_SANITIZER:-address}
logs=${FUZZ_LOG_DIR:-$(mktemp -d)}
mkdir -p "$logs"

# cargo-fuzz passes -Z flags (sanitizer, coverage instrumentation) to rustc;
# only the stable toolchain exists here, which accepts them with this.
export RUSTC_BOOTSTRAP=1
if ! command -v cargo-fuzz >/dev/null; then
  cargo install cargo-fuzz --version 0.13.2 --locked
fi

cd fuzz
if ! cargo fuzz build -a -s "$sanitizer" 2>"$logs/build.log"; then
  if [ "$sanitizer" = address ]; then
    echo "fuzz: the address sanitizer build failed (see below); retrying with -s none"
    tail -20 "$logs/build.log"
    sanitizer=none
    cargo fuzz build -a -s none
  else
    cat "$logs/build.log"; exit 1
  fi
fi

fail=0
for t in $targets; do
  work=$(mktemp -d)
  log="$logs/$t.log"
  # New inputs go to $work (first corpus dir); the committed seeds stay as they are.
  if cargo fuzz run -a -s "$sanitizer" "$t" "$work" "corpus/$t" -- \
      -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 -malloc_limit_mb=1024 \
      -print_final_stats=1 >"$log" 2>&1; then
    runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
    echo "fuzz: $t: ${runs:-?} executions in ${secs} s, no crash (sanitizer: $sanitizer)"
  else
    echo "fuzz: $t: FAILED (crash, timeout or out-of-memory); last lines of the log:"
    tail -80 "$log"
    ls -l "artifacts/$t" 2>/dev/null || true
    fail=1
  fi
  rm -rf "$work"
done
cd "$root"
if [ "$fail" -ne 0 ]; then
  echo "fuzz: FAILED (reproducers under fuzz/artifacts/)"
  exit 1
fi
echo "fuzz: all targets passed"
