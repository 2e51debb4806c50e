#!/usr/bin/env bash
# Runs every test: the Rust suites, then Python readers (zarr-python, ome-zarr-py, scipy)
# against stores the CLI writes. Needs only the Rust toolchain and python3; Python packages
# go into .venv. STEREOCT_REQUIRE_GPU=1 turns "no GPU adapter" into a failure.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r tests/python/requirements.txt

cargo test --workspace --release

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cargo run --release -q -p stereoct-ingest --example write_sample_store -- "$work/sample.zarr"
bin=target/release/stereoct
export STEREOCT_BIN="$PWD/$bin"
"$bin" synth --out "$work/build" --layers 3 --seed 11
"$bin" ingest "$work/build" --out "$work/build.zarr"

STEREOCT_TEST_STORE="$work/sample.zarr" \
STEREOCT_TEST_BUILD="$work/build" \
STEREOCT_TEST_BUILD_STORE="$work/build.zarr" \
  .venv/bin/python -m pytest -q tests/python
