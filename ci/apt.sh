#!/usr/bin/env bash
# Debian packages the checks use, installed when missing (needs root; skipped
# with a note otherwise): Mesa's lavapipe Vulkan driver, so the compositor's
# wgpu backend is tested on a CPU-only machine; GStreamer's tools, base/good
# plugins and Python plugin loader (with the system's PyGObject), for the
# pyengine GStreamer element's tests (tests/test_gst.py).
set -euo pipefail
PKGS=(mesa-vulkan-drivers libvulkan1
      gstreamer1.0-tools gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-python3-plugin-loader
      python3-gi python3-gst-1.0 gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0)
missing=()
for p in "${PKGS[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "apt: not root or no apt-get; missing ${missing[*]} (the wgpu and GStreamer tests then fail: run ci/test.sh with PYENGINE_REQUIRE_WGPU=0 PYENGINE_REQUIRE_GST=0 to let them skip)" >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
echo "apt: installed ${missing[*]}" >&2
