#!/usr/bin/env bash
# CI smoke test: builds every fuzz target (nightly, release with debug assertions, no
# sanitizer), seeds the corpora from the fixtures if needed, and runs each target for RUNS
# executions from the seeds (new inputs go to a temporary folder, not the corpora). Fails on
# the first crash, timeout or OOM, whose input is left in fuzz/artifacts/TARGET/.
#
# Usage: fuzz/smoke.sh [RUNS]   (default 20000)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
runs="${1:-20000}"
start=$(date +%s)
(cd "$here" && cargo +nightly fuzz build -O -a -s none)
built=$(date +%s)
[ -d "$here/seeds" ] || "$here/seed.sh"
bin="$here/target/x86_64-unknown-linux-gnu/release"
export TMPDIR=/dev/shm
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
targets="$(python3 -c "import json,sys; print(' '.join(json.load(open(sys.argv[1]))))" "$here/max_len.json")"
for t in $targets; do
    max_len="$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])" "$here/max_len.json" "$t")"
    mkdir -p "$tmp/$t" "$here/artifacts/$t" "$here/seeds/$t"
    t0=$(date +%s)
    if ! "$bin/$t" -max_len="$max_len" -rss_limit_mb=2048 -timeout=10 -runs="$runs" \
        -artifact_prefix="$here/artifacts/$t/" "$tmp/$t" "$here/seeds/$t" >"$tmp/$t.log" 2>&1; then
        tail -40 "$tmp/$t.log"
        echo "smoke: $t FAILED (input in fuzz/artifacts/$t/)" >&2
        exit 1
    fi
    rm -rf /dev/shm/ereformer-fuzz-"$t"-*
    echo "smoke: $t $(grep -oE '#[0-9]+\s+DONE.*' "$tmp/$t.log" | head -1) in $(($(date +%s) - t0)) s"
done
echo "smoke: build $((built - start)) s, all targets $(($(date +%s) - built)) s"
