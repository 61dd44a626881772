#!/usr/bin/env bash
# Debian packages the checks use, installed when missing (needs root; skipped
# with a note otherwise): Mesa's lavapipe Vulkan driver, so the compositor's
# wgpu backend is tested on a CPU-only machine.
set -euo pipefail
PKGS=(mesa-vulkan-drivers libvulkan1)
missing=()
for p in "${PKGS[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "apt: not root or no apt-get; missing ${missing[*]} (the wgpu test then fails: run ci/test.sh with PYENGINE_REQUIRE_WGPU=0 to let it skip)" >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
echo "apt: installed ${missing[*]}" >&2
