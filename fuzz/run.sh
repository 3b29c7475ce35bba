#!/usr/bin/env bash
# Runs one fuzz target on one core with the project's settings, growing fuzz/corpus/TARGET
# from fuzz/seeds/TARGET; crashes, timeouts and OOMs land in fuzz/artifacts/TARGET/, the log
# in fuzz/logs/TARGET.log.
#
# Usage: fuzz/run.sh TARGET [RUNS] [more libFuzzer flags]   (RUNS default 10000000)
# Build first: cd fuzz && cargo +nightly fuzz build -O -a -s none
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
t="$1"
runs="${2:-10000000}"
shift $(($# < 2 ? $# : 2))
bin="${FUZZ_BIN_DIR:-$here/target/x86_64-unknown-linux-gnu/release}/$t"
max_len="$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])" "$here/max_len.json" "$t")"
mkdir -p "$here/corpus/$t" "$here/artifacts/$t" "$here/logs" "$here/seeds/$t"
# Scratch files of the path-only APIs go to /dev/shm (see src/lib.rs); sqlite's temp files too.
export TMPDIR=/dev/shm
set +e
nice -n 10 "$bin" -max_len="$max_len" -rss_limit_mb=2048 -timeout=10 -runs="$runs" \
    -artifact_prefix="$here/artifacts/$t/" -print_final_stats=1 "$@" \
    "$here/corpus/$t" "$here/seeds/$t" 2>&1 | tee "$here/logs/$t.log" | grep -E "DONE|ERROR|SUMMARY|Done|crash|timeout|oom"
status=${PIPESTATUS[0]}
set -e
# libFuzzer's per-process scratch folders (src/lib.rs, Scratch).
rm -rf /dev/shm/ereformer-fuzz-"$t"-*
exit "$status"
