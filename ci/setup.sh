#!/usr/bin/env bash
# Set up everything pyengine needs, idempotently, from the project's own files:
# a virtual environment in .venv with the package (Rust extension built by
# maturin) and its test tools. Safe to run again; fast when nothing changed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PY=${PYTHON:-python3}
if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo (Rust) is required to build pyengine's compositor" >&2
    exit 1
fi
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
.venv/bin/python -m pip install -q --upgrade pip
# The package itself (maturin builds engine_rs into pyengine/_native), the test tools
# and the optional extras named in $EXTRAS (default: test; ci/test.sh adds annotate
# (dlib) and ray, which the tests exercise).
.venv/bin/python -m pip install -q -e ".[${EXTRAS:-test}]"
# Keep PoCL's compiled-kernel cache with the checkout.
mkdir -p .cache/pocl
echo "setup: ok ($(.venv/bin/pyengine --version))" >&2
