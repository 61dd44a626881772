#!/usr/bin/env bash
# Set everything up and run the main job on the built-in demo data.
# This is the README's first command.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash ci/setup.sh
source ci/env.sh
mkdir -p "$POCL_CACHE_DIR" "$PYENGINE_CACHE"
pyengine demo "$@"
