# Sourced by the ci/ scripts: environment shared by the demo and the tests.
export POCL_CACHE_DIR="${POCL_CACHE_DIR:-$PWD/.cache/pocl}"
export PYENGINE_CACHE="${PYENGINE_CACHE:-$PWD/.cache/pyengine}"
export PATH="$PWD/.venv/bin:$PATH"
