#!/usr/bin/env bash
# Seeds the fuzz corpora: small recordings of every format written from the shared fixtures
# and the repository's own files (examples/recordings/, weights/), one folder per target.
#
# Usage: fuzz/seed.sh [OUT_DIR]   (default fuzz/seeds)
# The fixtures are found through $EREFORMER_SHARED (default ../shared beside the repository).
# Needs python3; the zstd and lz4 tools, where installed, add the compressed variants.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
shared="${EREFORMER_SHARED:-$repo/../shared}"
out="${1:-$here/seeds}"
if [ ! -d "$shared/fixtures" ]; then
    echo "seed.sh: no fixtures at $shared/fixtures (set EREFORMER_SHARED)" >&2
    exit 1
fi
rm -rf "$out"
python3 "$here/seed.py" "$shared" "$repo" "$out"
