#!/usr/bin/env bash
# Installs what a fresh Debian bookworm machine lacks for the test suite:
# Mesa's lavapipe Vulkan driver (wgpu tests), at 25.x from bookworm-backports,
# since bookworm's own 22.3 is too old for wgpu's WGSL path; and python3 (stdlib
# only) for the test that drives `lastmeter serve` with tools/spot_client.py.
set -euo pipefail
if [ ! -f /etc/apt/sources.list.d/backports.sources ]; then
  cat > /etc/apt/sources.list.d/backports.sources <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
command -v python3 >/dev/null || apt-get install -y -qq python3 >/dev/null
