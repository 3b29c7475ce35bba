#!/usr/bin/env bash
# CI for the Python package (issue 5): build and install the wheel into a virtual environment
# with `pip install ./crates/ereformer-py`, then run the pytest suite and stubtest.
#
#   crates/ereformer-py/ci.sh            # from anywhere; the shared test data is <repo>/../shared
#
# Environment: PYTHON (default python3), EREFORMER_PY_VENV (default <repo>/target/py-venv, kept
# between runs), CARGO_TARGET_DIR (honoured by the wheel build, which uses the workspace's dev
# profile and so reuses what `cargo test` built), EREFORMER_SHARED (test data folder).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
venv=${EREFORMER_PY_VENV:-$root/target/py-venv}
python=${PYTHON:-python3}

t0=$(date +%s)
if [ ! -x "$venv/bin/python" ]; then
    "$python" -m venv "$venv"
fi
py="$venv/bin/python"
export PATH="$venv/bin:$PATH"  # the build backend runs the venv's `maturin`
"$py" -m pip install -q "maturin>=1.7,<2" "numpy>=1.21" pytest mypy mcap mcap-ros2-support
# Ray for `ereformer.distributed` (the `ray` extra); its tests fail here instead of skipping.
ta=$(date +%s)
"$py" -m pip install -q "ray>=2.9"
echo "ci.sh: ray installed in $(( $(date +%s) - ta )) s"
export EREFORMER_REQUIRE_RAY=1

t1=$(date +%s)
# No build isolation: the build uses the venv's maturin instead of fetching one per build.
"$py" -m pip install -q --no-build-isolation --force-reinstall --no-deps "$here"
t2=$(date +%s)
echo "ci.sh: wheel built and installed in $((t2 - t1)) s"

# From the tests folder, so that `import ereformer` is the installed package, not the sources.
cd "$here/tests"
EREFORMER_SKIP_STUBTEST=1 "$py" -m pytest -q -p no:cacheprovider .
"$py" -m mypy.stubtest ereformer
"$py" -m mypy --strict --no-incremental -p ereformer
t3=$(date +%s)
echo "ci.sh: tests $((t3 - t2)) s; total $((t3 - t0)) s"
