#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 60), starting from the committed seeds and
# regression inputs. Exits non-zero on the first crash, panic, timeout or memory blow-up; the
# input that did it is left under fuzz/artifacts/<target>/.
# Usage: fuzz/run.sh [SECONDS]   (needs cargo-fuzz: cargo install cargo-fuzz)
set -euo pipefail
secs=${1:-60}
case $secs in
  '' | *[!0-9]*)
    echo "usage: fuzz/run.sh [SECONDS]" >&2
    exit 2
    ;;
esac
cd "$(dirname "$0")"
if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "fuzz/run.sh: cargo-fuzz is not installed (cargo install cargo-fuzz)" >&2
  exit 2
fi
# cargo fuzz passes nightly-only compiler flags; this lets a stable toolchain accept them.
export RUSTC_BOOTSTRAP=1
cargo fuzz build
for target in $(cargo fuzz list); do
  # New inputs go to corpus/ (not committed); seeds and regressions are only read.
  mkdir -p "corpus/$target"
  # Long enough for the CSV reader to split its body into more than one 64 KiB chunk; short
  # elsewhere so the time goes into many small inputs (longer regression files are cut).
  max_len=16384
  if [ "$target" = vic3d_csv ]; then max_len=140000; fi
  echo "== $target: ${secs} s" >&2
  cargo fuzz run "$target" "corpus/$target" "seeds/$target" \
    "../ingest/tests/fuzz-regressions/$target" -- \
    -max_total_time="$secs" -max_len="$max_len" -rss_limit_mb=2048 -timeout=10 -print_final_stats=1
done
