#!/usr/bin/env bash
# Runs every test: the Rust suites, then Python readers (zarr-python, ome-zarr-py, scipy)
# against stores the CLI writes. Needs the Rust toolchain, python3 and network access the
# first time (crates.io for the build, PyPI for .venv); see README.md for the disk it takes.
#
# Tests that need hardware or a browser are #[ignore]d and listed at the end as skipped.
# STEREOCT_REQUIRE_GPU=1 runs the GPU tests (named *gpu*) and STEREOCT_REQUIRE_CHROMIUM=1
# the headless-browser test (named *chromium*); asked for, they fail without an adapter or a
# browser instead of being skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r tests/python/requirements.txt

log=$(mktemp)
work=$(mktemp -d)
trap 'rm -rf "$work" "$log"' EXIT
# The GPU test binaries open Mesa themselves; without a runtime directory it complains on
# every adapter it opens (the stereoct binary sets one up on its own).
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  export XDG_RUNTIME_DIR="$work/runtime"
  mkdir -m 700 "$XDG_RUNTIME_DIR"
fi

# Renders in the test processes keep their packed volumes here, not in ~/.cache (the CLI
# runs of the suites turn the cache off, but for the tests of the cache itself).
export STEREOCT_CACHE_DIR="$work/volume-cache"

cargo test --workspace --release 2>&1 | tee "$log"
# The opted-in ignored tests, by name; --tests leaves out doc tests.
opted=()
[ "${STEREOCT_REQUIRE_GPU:-}" = 1 ] && opted+=(gpu)
[ "${STEREOCT_REQUIRE_CHROMIUM:-}" = 1 ] && opted+=(chromium)
for filter in "${opted[@]}"; do
  echo "== ignored tests matching '$filter' (asked for)"
  cargo test --workspace --release --tests -- --ignored "$filter" 2>&1 | tee -a "$log"
done

cargo run --release -q -p stereoct-ingest --example write_sample_store -- "$work/sample.zarr"
bin=target/release/stereoct
export STEREOCT_BIN="$PWD/$bin"
"$bin" synth --out "$work/build" --layers 3 --seed 11
"$bin" ingest "$work/build" --out "$work/build.zarr"

STEREOCT_TEST_STORE="$work/sample.zarr" \
STEREOCT_TEST_BUILD="$work/build" \
STEREOCT_TEST_BUILD_STORE="$work/build.zarr" \
  .venv/bin/python -m pytest -q tests/python

# What did not run, and why: "test NAME ... ignored, REASON" lines of the first pass, less
# those an opted-in pass ran ("test NAME ... ok").
skipped=$(
  awk '/^test .* \.\.\. ignored/ { name = $2; sub(/^.*\.\.\. ignored(, )?/, ""); why[name] = ($0 == "" ? "no reason given" : $0) }
       /^test .* \.\.\. ok$/ { delete why[$2] }
       END { for (n in why) print why[n] }' "$log" | sort | uniq -c
)
if [ -n "$skipped" ]; then
  echo "skipped tests (count, reason):"
  echo "$skipped"
else
  echo "skipped tests: none"
fi
