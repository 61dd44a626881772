#!/usr/bin/env bash
# Set everything up and run every check: Rust format, lints and tests, Python
# lint and tests. This is the README's test command and what CI runs.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
EXTRAS=test,annotate,ray bash ci/setup.sh
bash ci/apt.sh
source ci/env.sh
mkdir -p "$POCL_CACHE_DIR" "$PYENGINE_CACHE"

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets -- -D warnings
cargo clippy --workspace --all-targets --features engine_rs/python -- -D warnings
echo "== cargo test"
cargo test --workspace
echo "== cargo test --features wgpu (GPU backend on Mesa lavapipe from ci/apt.sh; no adapter fails the step unless PYENGINE_REQUIRE_WGPU=0)"
PYENGINE_REQUIRE_WGPU="${PYENGINE_REQUIRE_WGPU:-1}" cargo test --workspace --features engine_rs/wgpu --test compose wgpu -- --nocapture
echo "== ruff"
ruff check pyengine tests ci
echo "== pytest"
set +e
# the GStreamer element tests need ci/apt.sh's packages: their absence fails them unless PYENGINE_REQUIRE_GST=0
PYENGINE_REQUIRE_GST="${PYENGINE_REQUIRE_GST:-1}" python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "pytest collected no tests" >&2
    exit 1
fi
exit "$rc"
