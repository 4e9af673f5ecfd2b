#!/usr/bin/env bash
# Headless Chromium for tests/report (Debian's `chromium` package; no browser download of its
# own). Installs it only where it is missing.
set -euo pipefail
if dpkg-query -W -f='${Status}' chromium 2>/dev/null | grep -q "install ok installed"; then
    exit 0
fi
echo "installing chromium"
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium
